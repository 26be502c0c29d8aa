"""The level-set stage's reinitialisation alone on a cluster the conversion has just written (the
case CLUSTER of tests/test_conversion_stage.py, 16^3): the pocket's air, its labelled cells
(find_pockets: air cells and two layers of the smeared band) and how far the reinitialisation
moved phi, three times over (docs/conversion.md, "What broke the pour").

    python bench/conversion_reinit_only.py OUTDIR [KEY=VALUE ...]    # from the repository root
"""
import sys
sys.path.insert(0, "tests")
import numpy as np
from test_conversion_stage import CLUSTER, _parsed
from hybrid_mp import api
from hybrid_mp.interface.pockets import find_pockets
from hybrid_mp.conversion.transfer import air_volume
config = api.scene("pour", _parsed([*CLUSTER, *sys.argv[2:]]))
with api.Run(config, sys.argv[1]) as r:
    conv = next(s for s in r.sim.stages if s.name == "conversion")
    ls = next(s for s in r.sim.stages if s.name == "levelset")
    r.advance(1)
    phi = r.state.interface.phi_leaf
    h = phi.grid.h
    def show(tag):
        p = find_pockets(phi, conv.open_faces)
        print(tag, "pocket air %.4e" % p.table["volume"].sum(), "labelled cells", int((p.labels >= 0).sum()), "air cells (phi > 0)", int((phi.owned > 0).sum()), "whole air %.6e" % air_volume(phi.owned, h, 3), flush=True)
    show("after the write")
    before = phi.owned.copy()
    for k in range(3):
        ls.reinit_phi(phi)
        d = phi.owned - before
        show(f"reinit {k+1}")
        m = (p := find_pockets(phi, conv.open_faces)).labels >= 0
        print("   max |change| in pocket cells / h %.3f" % (np.abs(d[m]).max() / h), "cells whose sign changed", int((np.sign(phi.owned) != np.sign(before)).sum()))
        before = phi.owned.copy()
