"""Does a cluster the conversion writes into the level set gain air in the next steps, and is
it the reinitialisation? The case CLUSTER of tests/test_conversion_stage.py (pour at 16^3
without its jet, 40 bubbles converted in step 1): the pockets' smeared air after each of 4
steps against the air written (docs/conversion.md, "What broke the pour").

    python bench/conversion_reinit_gain.py OUTDIR [KEY=VALUE ...]    # from the repository root; e.g. levelset.reinit_every=1000
"""
import sys
sys.path.insert(0, "tests")
from test_conversion_stage import CLUSTER, _parsed
from hybrid_mp import api
from hybrid_mp.interface.pockets import find_pockets

extra = sys.argv[2:]
config = api.scene("pour", _parsed([*CLUSTER, *extra]))
with api.Run(config, sys.argv[1]) as r:
    conv = next(s for s in r.sim.stages if s.name == "conversion")
    for k in range(4):
        r.advance(1)
        p = find_pockets(r.state.interface.phi_leaf, conv.open_faces)
        f = conv.figures()
        print(k + 1, extra, "pockets", len(p.table), "air %.4e" % p.table["volume"].sum(),
              "to_levelset_air_total %.4e" % f["to_levelset_air_total"], "levelset_air %+.3e" % f["levelset_air"], flush=True)
