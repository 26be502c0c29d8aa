"""Stage `conversion`: SPH bubbles and level-set air interchangeable (seed section 4.2, eq. 14).

Runs after the bubble stage, before the flow (conversion.enabled; needs bubbles.enabled). Every
`conversion.every` steps (state.step % every == 0) it:

1. labels the level set's air pockets inside the water (`interface.pockets.find_pockets` on
   phi_leaf; open air is what touches a face with boundary kind "open");
1b. (conversion.hold) puts every pocket back to the air it held at the last search
   (`_hold`): the pockets of then and now are joined into groups through the cells they
   share (each cell's class then is kept with its pocket's label), and each group's phi is
   shifted by one constant on its labelled cells until its smeared air is its pockets' air
   then (after that search's conversions), less what vented, plus what was pinched off from
   the open air: the level set's advection and reinitialisation take some percent a step
   of pockets a few cells across (about 5% of the test's fresh 3.2-cell pocket), which
   without the hold was the whole of the air budget's drift (docs/conversion.md);
2. sorts the bubbles the bubble stage removed this step because their centre was in air (hand-
   over "burst_bubbles", put by `Bubbles._burst`): in a pocket they are ABSORBED (their air is
   written into that pocket with eq. 14), elsewhere they BURST at the surface;
3. level set -> SPH: every pocket whose equivalent diameter is below `conversion.to_bubbles`
   leaf cells becomes bubbles (`transfer.pockets_to_bubbles`, all such pockets from one list
   of their cells); its cells, and the water cells of the smeared band one face step beyond
   the labels (which still hold some air in the smeared measure), become water, and the
   bubbles hold exactly the air that took from the level set (plus that of any bubble
   absorbed into the pocket this step);
4. SPH -> level set: every bubble cluster (`particles.clusters.find_clusters`, bubbles joined
   when within the SPH support, bubbles.support radii) whose equivalent diameter reaches
   `conversion.to_levelset` leaf cells is written into phi_leaf with eq. 14
   (`transfer.write_clusters`: each cluster's iso-value bisected so the air added equals the
   cluster's air, all clusters in one call, one allreduce per iteration for all) and its
   bubbles are removed. Each trial merge is first redistanced on its box (`_redistance`: the
   level-set stage's reinitialisation, twice, on those cells only, the open air and its
   band left as they are) and the air is measured and written as that distance: eq. 14's field is far steeper than a distance on the water
   side, and the next step's reinitialisation grew the test's cluster by +59% when it was
   written as it was (docs/conversion.md). A cluster stays SPH this step (`refused`) when its
   kernel supports reach a cell of the open air or of its smeared band (pocket label OPEN):
   there eq. 14 turns the thin water between the cluster and the atmosphere into air and the
   new air joins the open air, which at the jet's foot of the 32^3 pour made 13 m/s air jets
   and broke the surface into spray (docs/conversion.md); or when eq. 14 cannot add its air
   within 1% (its supports reach into air that is already there), or when its eq. 14
   pockets, made on its own in water (`transfer.eq14_pieces`, local), would include one
   below to_bubbles: a loose cluster's iso-surface splits, and the next search turned those
   pieces straight back into bubbles (the flip-flop of the 40,000-bubble plume, every other
   step, docs/performance.md), against the hysteresis to_bubbles < to_levelset is for;
5. writes the changed owned leaf cells through `Interface.set_phi` (ghosts, mask, clamp,
   restriction) and reseeds the markers in the changed cells and one cell around them
   (`Interface.reseed`, particle level set only);
6. momentum: the air that leaves the SPH set carries P_in = sum rho_air a_p v_p (a_p the air of
   bubble p), the bubbles made from pockets carry P_out (their velocity is the grid's at their
   centre). The difference goes to the grid: the faces whose density the write changed (1/rho
   from `Interface.face_coefficients` before and after, wall faces excluded) get one velocity
   increment per component, du_d = (P_in - P_out)_d / sum_f rho_f V_f (rho_f the new density),
   so sum_f rho_f (u_f' - u_f) V_f = P_in - P_out exactly: the momentum at the new densities
   of grid and bubbles together is unchanged (tests/test_conversion_stage.py). The water that a
   conversion turns into air (and back) carries no momentum of its own in this account: the
   grid saw water where the sub-grid bubbles were.

A search step with nothing to convert (no small pocket, no absorbed bubble, no cluster
above to_levelset) labels and counts only: no copy of phi, no pass over the whole block
beyond the labelling and the cells' classes.

Between those steps the stage only counts: every bubble the bubble stage removed in air
bursts (with every > 1 a bubble that enters a pocket between two searches counts as burst, and
the pocket figures are those of the last search).

Air measure: a bubble holds `transfer.bubble_air` (4/3 pi r^3; pi r^2 in 2D), the level set
the smeared Heaviside's air (`transfer.air_volume`), as the pockets measure it.

Diagnostics (columns `conversion.NAME` of diagnostics.csv; the same every step; "total" ones
are running sums over the run, kept across restarts):
  searched          1 on the steps that labelled pockets and clusters, else 0
  pockets           pockets inside the water (last search, plus the clusters written into
                    the level set and minus the pockets turned into bubbles since)
  pocket_air        their air (last search, minus the air of the pockets turned into bubbles,
                    plus the air written into the level set since)
  bubble_air        air in the bubbles after this stage
  created_air_total air of the bubbles the bubble stage made (escaped markers, sources)
  burst, burst_air  bubbles that burst at the surface this step, and their air
  absorbed, absorbed_air       bubbles absorbed into a level-set pocket this step, their air
  to_levelset, to_levelset_air clusters written into the level set this step, their air
  refused           clusters above to_levelset left as bubbles: their supports reach the
                    open air, or eq. 14 could not add their air within 1% (bubbles reaching
                    into air already, packed denser than their own air), or eq. 14 would
                    split them into a pocket below to_bubbles
  to_bubbles, to_bubbles_air   pockets turned into bubbles this step, their air
  levelset_air_change          the change of the level set's whole air (smeared measure) by
                               this step's writes
  air_error         levelset_air_change - (to_levelset_air + absorbed air that went into a
                    pocket that stays - to_bubbles_air + held_air): what this step's writes created
                    (+) or lost (-) in the level set
  vented_air        air of pockets that joined the open air since the last search: the air
                    now in open-air cells that were pocket cells then (the field
                    "pocket_class" keeps each cell's class at the last search, after its
                    conversions)
  formed_air        air the level set pinched off from the open air since the last search:
                    all the air of the pockets that hold a cell that was open air then,
                    outside the cells that were pocket cells then (the water cells the
                    closing interface swept over in the meantime included)
  band_air          air the pockets turned into bubbles this step took from the water cells
                    of the smeared band beyond their labels (part of to_bubbles_air that no
                    pocket held: it enters the entrained air here)
  levelset_air      the rest of the pockets' air change since the last search, after this
                    search's hold: what the level set's advection, reinitialisation and
                    markers gained (+) or lost (-) that the hold did not put back
  held_air          the air the hold added (+) or took (-) this step
  burst_air_total, absorbed_air_total, to_levelset_air_total, to_bubbles_air_total,
  air_error_total, vented_air_total, formed_air_total, band_air_total, levelset_air_total,
  held_air_total    the running sums of those
  to_levelset_total, to_bubbles_total, absorbed_total, burst_total  running counts
  entrained_air     pocket_air + bubble_air + burst_air_total + vented_air_total: the entrained
                    air there is plus what has left through the surface (absorbed air is
                    inside pocket_air, or in bubble_air once its pocket turned into bubbles).
                    The budget closes by construction: entrained_air = the air at the start
                    + created_air_total + formed_air_total + band_air_total
                    + levelset_air_total, so
                    levelset_air_total is the drift (the air the level set lost or made)
  momentum          |P_in - P_out| given to the grid this step
"""

import math

import numpy as np

from hybrid_mp.conversion.transfer import (
    bubble_air,
    bubble_radius,
    eq14_pieces,
    pockets_to_bubbles,
    write_clusters,
)
from hybrid_mp.core.grid import FACES
from hybrid_mp.core.profiling import log_event
from hybrid_mp.core.simulation import Stage
from hybrid_mp.interface.levelset import KEEP_INTERFACE
from hybrid_mp.interface.phase import HALF_WIDTH, heaviside_water
from hybrid_mp.interface.pockets import OPEN, WATER, equivalent_diameter, find_pockets
from hybrid_mp.interface.reinit import Reinitializer
from hybrid_mp.kernels.particles import sample_mac
from hybrid_mp.particles.clusters import find_clusters

KEEP = 0.01  # a cluster is written only if eq. 14 adds its air within this fraction
# reinitialisations of a written merge (`_redistance`): after one, the interface cells it
# rescaled are held by the next one, which still moved them 0.12 h (+0.17% of the test's
# cluster's air); after two the next reinitialisation changes nothing (0.000 h)
REDISTANCE_PASSES = 2
BURST = "burst_bubbles"  # the hand-over the bubble stage puts its burst bubbles on
# running sums kept in state.meta (so a restart continues them)
TOTALS = ("created_air_total", "burst_air_total", "absorbed_air_total", "to_levelset_air_total",
          "to_bubbles_air_total", "air_error_total", "to_levelset_total", "to_bubbles_total",
          "absorbed_total", "burst_total", "formed_air_total", "vented_air_total",
          "levelset_air_total", "band_air_total", "held_air_total")
STEP = ("searched", "burst", "burst_air", "absorbed", "absorbed_air", "to_levelset",
        "to_levelset_air", "refused", "to_bubbles", "to_bubbles_air", "levelset_air_change",
        "air_error", "formed_air", "vented_air", "band_air", "levelset_air", "held_air",
        "momentum")
KEYS = ("searched", "pockets", "pocket_air", "bubble_air", "created_air_total", "burst",
        "burst_air", "absorbed", "absorbed_air", "to_levelset", "to_levelset_air", "refused",
        "to_bubbles", "to_bubbles_air", "levelset_air_change", "air_error", "formed_air",
        "vented_air", "band_air", "levelset_air", "held_air", *TOTALS[1:], "entrained_air",
        "momentum")
# what a leaf cell was at the last search (the field "pocket_class", checkpointed)
# (a pocket cell holds POCKET_CELL + its pocket's label then: the hold matches pockets by it)
WATER_CELL, OPEN_CELL, POCKET_CELL = 0.0, 1.0, 2.0
HOLD_SHIFT = 0.5  # the hold shifts a pocket's phi by at most this many leaf cells
HOLD_TOL = 1e-9  # ... until its air is its air at the last search to this fraction


def _mpi():
    from mpi4py import MPI

    return MPI


class Conversion(Stage):
    name = "conversion"

    def __init__(self, config):
        c = config["conversion"]
        self.every = c["every"]
        self.to_levelset, self.to_bubbles = c["to_levelset"], c["to_bubbles"]
        self.hold = c["hold"]
        self.support = config["bubbles"]["support"]
        self.rho_w, self.rho_a = config["fluid"]["rho_water"], config["fluid"]["rho_air"]
        self.rule = config["pressure"]["density"]
        self.r_max_cells = config["bubbles"]["radius_max"]
        self.open_faces = tuple(f for f in FACES if f in config["boundary"]
                                and config["boundary"][f] == "open")
        ls = config["levelset"]
        self.reinit_args = (ls["reinit_band"] if ls["reinit_band"] > 0 else None,
                            ls["reinit_order"],
                            KEEP_INTERFACE[ls["reinit_interface"]])
        self._figures = {}

    # -- setup / restart -------------------------------------------------------------------
    def setup(self, state, restart=False):
        g = state.grid
        self.grid, self.dim = g, g.dim
        self.iface = state.interface
        self.leaf = self.iface.leaf
        self.h = self.leaf.h
        self.bubbles = state.particles["bubbles"]
        state.handover.declare(BURST, "burst")
        self.vel_org = np.zeros((3, 3))
        for c in range(g.dim):
            self.vel_org[c] = g.local_origin(g.faces[c])
        lay = self.leaf.cells
        self.own_lo = np.array(lay.own_start[: g.dim], dtype=np.int64)
        self.own_hi = self.own_lo + np.array(lay.own_shape[: g.dim], dtype=np.int64)
        self.previous = self.leaf.new_field("pocket_class", lay)
        band, order, self.keep_interface = self.reinit_args
        self.reinit = Reinitializer(self.leaf, band=band, order=order)
        self._scratch = None
        self._had_pockets = True  # (unknown: a restored pocket_class may hold pocket cells)
        state.fields["pocket_class"] = self.previous
        state.rebuildable.add("pocket_class")  # restored() labels it again if a checkpoint lacks it
        if not restart:
            self.restored(state)  # (on a restart the driver calls it once the meta is read)

    def restored(self, state):
        """The diagnostics from the meta a restart filled (collective: nothing to reduce); a
        fresh start, or a checkpoint of a run without the conversion (--set
        conversion.enabled=true on a restart), starts the running sums at 0 (collective: the
        meta is the same on every rank)."""
        if "conversion_bubble_air" not in state.meta:
            for key in TOTALS:
                state.meta[f"conversion_{key}"] = 0.0
            pockets = self._pockets()
            self.previous.owned[...] = _cells(pockets.labels)
            state.meta["conversion_held"] = _held(pockets.table)
            state.meta["conversion_pockets"] = float(len(pockets.table))
            state.meta["conversion_pocket_air"] = float(pockets.table["volume"].sum())
            state.meta["conversion_bubble_air"] = self._bubble_air()
        for key in TOTALS:  # a checkpoint of a version without some of the sums
            state.meta.setdefault(f"conversion_{key}", 0.0)
        state.meta.setdefault("conversion_held", np.zeros((0, 2)))  # (nothing to hold then)
        self._figures = self._measure(state, {}, state.meta["conversion_bubble_air"])

    # -- one step --------------------------------------------------------------------------
    def step(self, state, dt):
        meta = state.meta
        self.velocity = state.velocity
        burst = state.handover.take(BURST)
        b_pos, b_rad, b_vel, b_id = _unpack(burst)
        air_now = self._bubble_air()  # after the bubble stage, before any conversion
        burst_all = self._sum(float(bubble_air(b_rad, self.dim).sum()))
        meta["conversion_created_air_total"] += air_now - meta["conversion_bubble_air"] + burst_all
        step = dict.fromkeys(STEP, 0.0)
        if state.step % self.every:
            step["burst"] = self._sum(len(b_rad))
            step["burst_air"] = burst_all
        else:
            step.update(self._convert(state, b_pos, b_rad, b_vel, b_id))
        bubble_air_after = self._bubble_air()
        meta["conversion_bubble_air"] = bubble_air_after
        for key in ("burst_air", "absorbed_air", "to_levelset_air", "to_bubbles_air",
                    "air_error", "formed_air", "vented_air", "band_air", "levelset_air",
                    "held_air"):
            meta[f"conversion_{key}_total"] += step[key]
        for key in ("to_levelset", "to_bubbles", "absorbed", "burst"):
            meta[f"conversion_{key}_total"] += step[key]
        self._figures = self._measure(state, step, bubble_air_after)

    def _convert(self, state, b_pos, b_rad, b_vel, b_id):
        """Collective: steps 1-6 of the module docstring; this step's figures."""
        dim, h, comm = self.dim, self.h, self.grid.comm
        phi = self.iface.phi_leaf
        lay = self.leaf.cells
        pockets = self._pockets()
        table, labels = pockets.table, pockets.labels
        out = {"searched": 1.0, "held_air": 0.0}
        classes = _classes(labels)
        out.update(self._pocket_budget(state.meta, phi.owned, labels, classes, table))
        owned = lay.owned
        work = _Work(phi, owned)  # the ghosted block copied on the first write
        held_cells = np.empty(0, np.int64)
        if self.hold:  # 1b. each pocket back to the air it held at the last search
            table, out["held_air"], held_cells = self._hold(state.meta, work, labels, table)
            out["levelset_air"] += out["held_air"]
        state.meta["conversion_pockets"] = float(len(table))
        state.meta["conversion_pocket_air"] = float(table["volume"].sum())
        # 2. burst bubbles in a pocket are absorbed, the others burst
        cell = self._owned_cell(b_pos)
        lab = labels[cell[2], cell[1], cell[0]] if len(b_rad) else np.empty(0, np.int64)
        inside = lab >= 0
        out["burst"] = self._sum(int((~inside).sum()))
        out["burst_air"] = self._sum(float(bubble_air(b_rad[~inside], dim).sum()))
        absorbed = _gather(comm, b_id[inside], lab[inside], b_pos[inside], b_rad[inside],
                           b_vel[inside])
        out["absorbed"] = float(len(absorbed["id"]))
        a_air = bubble_air(absorbed["radius"], dim)
        out["absorbed_air"] = float(a_air.sum())
        p_in = self.rho_a * (a_air[:, None] * absorbed["velocity"]).sum(axis=0)
        # 3. level set -> SPH: small pockets (with what was absorbed into them)
        small = table[table["diameter"] < self.to_bubbles * h]
        new_pos, new_rad, pocket_air, turned = self._pockets_to_bubbles(work, labels, small,
                                                                         absorbed, a_air)
        out["to_bubbles"] = float(len(small))
        out["to_bubbles_air"] = pocket_air
        # the band cells beyond the pockets' labels gave air no pocket held: it joins the
        # entrained air here (it was the level set's, not a pocket's)
        held = float(small["volume"].sum())
        out["band_air"] = pocket_air - held
        classes.reshape(-1)[turned] = WATER_CELL  # the pockets that became bubbles
        # 2. (cont.) bubbles absorbed into the pockets that stay: eq. 14 into that pocket
        into_levelset, groups = 0.0, []
        for label in np.unique(absorbed["label"]):
            if label in small["label"]:
                continue
            take = absorbed["label"] == label
            into_levelset += float(a_air[take].sum())
            groups.append((absorbed["position"][take], absorbed["radius"][take],
                           self.support * absorbed["radius"][take]))
        written = [np.empty(0, np.int64)]
        if groups:  # (the open air and its band are not redistanced: not this pocket's)
            written.append(write_clusters(work.block(), owned, self.leaf.local_origin(lay), h,
                                          dim, groups, comm, redistance=self._redistance,
                                          fixed=_near_open(labels, work.block().shape, owned))[3])
        # 4. SPH -> level set: clusters that reached to_levelset
        removed, p_clusters, count, refused, cells = self._clusters_to_phi(work, owned, lay,
                                                                           labels)
        written.append(cells)
        p_in = p_in + p_clusters
        out["to_levelset"], out["to_levelset_air"] = float(count), removed
        out["refused"] = float(refused)
        written = np.unique(np.concatenate(written))
        if len(written):
            now = work.owned_values(written)
            classes.reshape(-1)[written[now > -HALF_WIDTH * h]] = POCKET_CELL
        # whether `previous` may hold a pocket cell (global: the table, the clusters written)
        self._had_pockets = bool(len(table)) or out["to_levelset"] > 0
        # 5., 6. write, reseed, momentum; then the bubbles made from pockets
        new_vel = self._add_bubbles(new_pos, new_rad)
        p_out = self.rho_a * (bubble_air(new_rad, dim)[:, None] * new_vel).sum(axis=0)
        candidates = np.union1d(np.union1d(turned, written), held_cells)
        out["levelset_air_change"] = self._write(state, work, candidates, lay, p_in - p_out)
        if not self.hold:
            self.previous.owned[...] = classes
        elif comm.allreduce(len(written)):  # the written air's pockets, as the next search sees them
            after = self._pockets()
            cells = _cells(after.labels)
            # a pocket cell of the write that joined the open air (an absorption next to it)
            # stays a pocket cell without a target: the next search counts it as vented
            lost = (classes >= POCKET_CELL) & (after.labels == OPEN)
            cells[lost] = POCKET_CELL + float(np.prod(self.leaf.n, dtype=np.int64))
            self.previous.owned[...] = cells
            state.meta["conversion_held"] = _held(after.table)
        else:  # the pockets that stay (after the hold) are the search's
            cells = _cells(labels)
            cells.reshape(-1)[turned] = WATER_CELL
            self.previous.owned[...] = cells
            state.meta["conversion_held"] = _held(table[table["diameter"] >= self.to_bubbles * h])
        out["momentum"] = float(np.linalg.norm((p_in - p_out)[:dim]))
        # the pockets after the writes (until the next search): those that stayed, with the air
        # written into them, and the clusters as pockets of their own
        state.meta["conversion_pockets"] += out["to_levelset"] - out["to_bubbles"]
        state.meta["conversion_pocket_air"] += out["to_levelset_air"] + into_levelset - held
        out["air_error"] = out["levelset_air_change"] - (
            out["to_levelset_air"] + into_levelset - out["to_bubbles_air"] + out["held_air"])
        return out

    def _pockets_to_bubbles(self, work, labels, small, absorbed, a_air):
        """Collective: step 3 for every pocket of `small` at once (the rows of the pockets
        below to_bubbles): their cells, and the water cells of the smeared band up to one more
        face step out (find_pockets grows labels 2 steps into the band; in 3D a band cell can
        lie 3 steps from the nearest air cell; a band cell next to two pockets goes to the
        first), become water in `work`; the bubbles hold exactly the air the level set gave up
        there plus what was absorbed into the pocket. Returns (positions, radii, their air, the
        flat indices of the owned cells that became water). Nothing is touched without small
        pockets."""
        dim, h = self.dim, self.h
        if not len(small):
            return np.zeros((0, 3)), np.zeros(0), 0.0, np.empty(0, np.int64)
        phi = self.iface.phi_leaf.owned
        cells, owner = _pocket_cells(labels, phi, small["label"], dim, h)
        shape = labels.shape
        kji = np.unravel_index(cells, shape)
        lay = self.leaf.cells
        gid = np.zeros(len(cells), np.int64)
        xyz = np.zeros((len(cells), 3))
        for d in range(dim):  # the owned cells' global indices and centres (grid.coordinates)
            idx = kji[2 - d] + lay.own_start[d]
            gid += idx * int(np.prod(self.leaf.n[:d], dtype=np.int64))
            xyz[:, d] = self.leaf.origin[d] + (idx + lay.stagger[d]) * h
        extra = np.array([float(a_air[absorbed["label"] == label].sum())
                          for label in small["label"]])
        values = work.owned_values(cells)  # (after the hold)
        pos, which, gone = pockets_to_bubbles(values, owner, gid, xyz, small["volume"] + extra,
                                              h, dim, self.r_max_cells * h, self.grid.comm)
        per = np.bincount(which, minlength=len(small))
        rad = bubble_radius((gone + extra)[which] / per[which], dim)
        work.set_owned(cells, -HALF_WIDTH * h)
        return pos, np.asarray(rad, dtype=float), float(gone.sum()), cells

    def _pocket_budget(self, meta, phi, labels, classes, table):
        """Collective: what happened to the pockets' air since the last search (after its
        conversions), from each cell's class then (`self.previous`) and now: VENTED, the air
        now in open-air cells that were pocket cells (pockets that joined the atmosphere);
        FORMED, the air the level set pinched off from the open air: a pocket that holds a
        cell of the open air of then is new from it, and all its air outside the pocket
        cells of then counts, the cells of water then that the closing interface swept over
        in the meantime included (counting only the cells that were open air left those in
        the drift); LEVELSET_AIR, the rest of the change of the pockets' air (what the level
        set's advection, reinitialisation and markers did to it; + gained, - lost)."""
        change = float(table["volume"].sum()) - meta["conversion_pocket_air"]
        if not len(table) and not self._had_pockets:  # (the same on every rank) no pocket
            # now, no pocket cell then: nothing vented or formed, the sums below are 0.0
            return {"vented_air": 0.0, "formed_air": 0.0, "levelset_air": change + 0.0 - 0.0}
        prev = self.previous.owned

        def air(cells):  # the smeared air of those cells (only theirs is computed)
            return self._sum(float((1.0 - heaviside_water(phi[cells], self.h)).sum()))

        vented = air((prev >= POCKET_CELL) & (classes == OPEN_CELL)) * self.h**self.dim
        pinched = self._formed_labels(labels)
        new = np.isin(labels, pinched) & (prev < POCKET_CELL)
        formed = air(new) * self.h**self.dim
        return {"vented_air": vented, "formed_air": formed,
                "levelset_air": change + vented - formed}

    def _sum_by(self, values, keys, which):
        """Collective: the sums of `values` (owned cells) by `keys` for each of `which`
        (sorted; the same on every rank), reduced over ranks."""
        at = np.searchsorted(which, keys)
        mine = at < len(which)
        mine[mine] = which[at[mine]] == keys[mine]
        out = _sums(at[mine], values[mine], len(which))
        if self.grid.comm.size > 1:
            self.grid.comm.Allreduce(_mpi().IN_PLACE, out)
        return out

    def _formed_labels(self, labels):
        """Collective: the pockets (labels, all ranks) holding a cell that was open air at the
        last search: pinched off from the atmosphere since."""
        mine = np.unique(labels[(self.previous.owned == OPEN_CELL) & (labels >= 0)])
        comm = self.grid.comm
        return np.unique(np.concatenate(comm.allgather(mine))) if comm.size > 1 else mine

    def _hold(self, meta, work, labels, table):
        """Collective: step 1b (conversion.hold). The pockets of the last search (each cell's
        class then is POCKET_CELL + its label) and of now are joined into groups through the
        cells they share (a pocket that moved on, merged or split stays in one group). Each
        group gets its pockets' phi shifted by one constant on their labelled cells (|shift| <=
        HOLD_SHIFT h, bisected on all groups at once, one allreduce an iteration) until their
        smeared air is what its pockets of then held after that search's conversions (meta
        "conversion_held"), less what the budget counts as vented (the air now in open-air
        cells that were their cells), plus what it counts as formed (the air of a pocket
        pinched off from the open air outside the pocket cells of then): the level set's
        advection and reinitialisation change small pockets by some percent a step, and the
        air must be the flow's. A pocket of then that is water or open air now has nothing to
        hold it. Returns (the table with the held pockets' volume and diameter, the air the
        hold added, the flat indices of the owned cells it changed)."""
        h, dim, comm = self.h, self.dim, self.grid.comm
        MPI = _mpi()
        prev = self.previous.owned
        then = prev >= POCKET_CELL
        pairs = np.unique(np.stack([(prev[then] - POCKET_CELL).astype(np.int64), labels[then]],
                                   axis=1), axis=0).reshape(-1, 2)
        if comm.size > 1:
            pairs = np.unique(np.concatenate(comm.allgather(pairs)), axis=0).reshape(-1, 2)
        held = meta["conversion_held"].reshape(-1, 2)
        into = pairs[:, 1] >= 0
        comp, olds, nows = _components(pairs[into])
        # a group that holds a pocket of then without a target (a restart of an older
        # version) keeps what the level set made
        bad_comp = comp["old"][~np.isin(olds, held[:, 0])]
        ok_now = ~np.isin(comp["now"], bad_comp)
        if not ok_now.any():
            return table, 0.0, np.empty(0, np.int64)
        groups, group_of_now = np.unique(comp["now"][ok_now], return_inverse=True)
        chosen = nows[ok_now]  # sorted
        ok_old = np.isin(comp["old"], groups)
        old_group = np.searchsorted(groups, comp["old"][ok_old])
        target = np.bincount(old_group, held[np.searchsorted(held[:, 0], olds[ok_old]), 1],
                             len(groups))
        # what the budget counts apart: the air now in open-air cells that were a group's
        # pocket cells (vented), and the air of its pockets pinched off from the open air
        # outside the pocket cells of then (formed): the target is what stays in the water
        vent = then & (labels == OPEN)
        vented = self._sum_by(_air_fraction(work, vent, h),
                              (prev[vent] - POCKET_CELL).astype(np.int64), olds[ok_old])
        target -= np.bincount(old_group, vented, len(groups)) * h**dim
        formed = self._formed_labels(labels)
        swept = (prev < POCKET_CELL) & np.isin(labels, formed)
        target += np.bincount(group_of_now, self._sum_by(_air_fraction(work, swept, h),
                                                         labels[swept], chosen),
                              len(groups)) * h**dim
        flat = labels.reshape(-1)
        cells = np.flatnonzero(np.isin(flat, chosen))
        owner = group_of_now[np.searchsorted(chosen, flat[cells])]
        values = work.owned_values(cells)

        def air(shift):
            a = _sums(owner, 1.0 - heaviside_water(values + shift[owner], h), len(groups))
            out = np.empty_like(a)
            comm.Allreduce(a, out, op=MPI.SUM)
            return out * h**dim

        lo, hi = np.full(len(groups), -HOLD_SHIFT * h), np.full(len(groups), HOLD_SHIFT * h)
        shift = np.zeros(len(groups))
        first = a = air(shift)
        target = np.where(target > 0.0, target, first)  # (all vented: nothing to hold)
        for _ in range(60):  # the same iterations on every rank (a is reduced)
            if np.all(np.abs(a - target) <= HOLD_TOL * target):
                break
            low = a < target
            lo[low], hi[~low] = shift[low], shift[~low]
            shift = 0.5 * (lo + hi)
            a = air(shift)
        moved = shift[owner] != 0.0
        if moved.any():  # (a step that holds nothing copies nothing)
            work.set_owned(cells[moved], values[moved] + shift[owner][moved])
        # each held pocket's own air after the shift (a group's pockets share one shift)
        mine = _sums(np.searchsorted(chosen, flat[cells]),
                     1.0 - heaviside_water(values + shift[owner], h), len(chosen))
        each = np.empty_like(mine)
        comm.Allreduce(mine, each, op=MPI.SUM)
        rows = np.searchsorted(table["label"], chosen)
        table = table.copy()
        table["volume"][rows] = each * h**dim
        table["diameter"][rows] = equivalent_diameter(table["volume"][rows], dim)
        return table, float((a - first).sum()), cells[moved]

    def _clusters_to_phi(self, work, owned, lay, pocket_labels):
        """Collective: write the clusters above to_levelset into `work` (`transfer.
        write_clusters`, all in one call), remove their bubbles; (their air, their momentum
        (3,), how many clusters, how many refused: clusters that would split into a pocket
        below to_bubbles (`_whole`), whose supports reach the open air or its smeared band
        (`pocket_labels` OPEN), or whose air eq. 14 could not add within KEEP, left as
        bubbles; the flat indices of the owned cells written)."""
        dim, h, comm, bs = self.dim, self.h, self.grid.comm, self.bubbles
        MPI = _mpi()
        r = bs["radius"]
        air = bubble_air(r, dim)
        cl = find_clusters(bs, self.support * r, r, bs["velocity"], self.rho_a * air)
        d_min = self.to_levelset * h
        if dim == 3:
            min_volume = math.pi / 6.0 * d_min**3
        else:  # the clusters' volumes are of spheres: sum 4/3 pi r^3 >= 4/3 r_min sum pi r^2
            r_min = comm.allreduce(float(r.min()) if len(r) else math.inf, op=MPI.MIN)
            min_volume = 4.0 / 3.0 * r_min * math.pi * d_min**2 / 4.0 if math.isfinite(r_min) else math.inf
        rows = cl.table(min_volume)
        members = cl.members(rows["label"]) if len(rows) else cl.members([])
        m_air = bubble_air(members["radius"], dim)
        labels, inverse = np.unique(members["label"], return_inverse=True)
        c_air = np.bincount(inverse, m_air, len(labels))
        big = labels[equivalent_diameter(c_air, dim) >= d_min]
        chosen = self._whole(big, members)
        if not len(chosen):
            return 0.0, np.zeros(3), 0, len(big), np.empty(0, np.int64)
        near_open = _near_open(pocket_labels, work.block().shape, owned)
        takes = [members["label"] == label for label in chosen]
        groups = [(members["position"][t], members["radius"][t], self.support * members["radius"][t])
                  for t in takes]
        _, _, ok, cells = write_clusters(work.block(), owned, self.leaf.local_origin(lay), h, dim,
                                         groups, comm, forbid=near_open, keep=KEEP,
                                         redistance=self._redistance, fixed=near_open)
        p = np.zeros(3)
        total = 0.0
        for take in (t for t, y in zip(takes, ok) if y):
            p += self.rho_a * (m_air[take][:, None] * members["velocity"][take]).sum(axis=0)
            total += float(m_air[take].sum())
        done = chosen[ok]
        if len(done):
            bs.remove(np.isin(cl.labels, done))
        return total, p, len(done), len(big) - len(done), cells

    def _whole(self, labels, members):
        """The clusters of `labels` whose eq. 14 pockets would all reach to_bubbles
        (`transfer.eq14_pieces`, the cluster alone in water; local, the same on every rank):
        a cluster that would split into a pocket below it stays SPH (refused), else the next
        search turned that pocket straight back into bubbles and the cluster was written
        again, every other step, each time the whole write's cost."""
        origin = np.zeros(3)
        origin[: self.dim] = self.leaf.origin[: self.dim]
        keep = []
        for label in labels:
            m = members[members["label"] == label]
            d = eq14_pieces(m["position"], m["radius"], self.support * m["radius"], origin,
                            self.h, self.dim)
            keep.append(not len(d) or d.min() >= self.to_bubbles * self.h)
        return labels[np.array(keep, dtype=bool)]

    def _add_bubbles(self, positions, radii):
        """Collective: the bubbles made from pockets (the same list on every rank) added on the
        ranks that own their cells, with the grid's velocity there; their velocities (all)."""
        comm = self.grid.comm
        n = len(radii)
        if not n:
            return np.zeros((0, 3))
        cell = np.floor((positions[:, : self.dim] - np.asarray(self.leaf.origin[: self.dim]))
                        / self.h).astype(np.int64)
        mine = np.all((cell >= self.own_lo) & (cell < self.own_hi), axis=1)
        vel = np.zeros((n, 3))
        pos = np.ascontiguousarray(positions[mine])
        u = np.empty((len(pos), 3))
        a, b, c = self.velocity.arrays()
        sample_mac(a, b, c, self.vel_org, self.grid.h, self.dim, pos, len(pos), u)
        vel[mine] = u
        comm.Allreduce(_mpi().IN_PLACE, vel)  # each bubble has one owner
        self.bubbles.add(pos, keys=np.flatnonzero(mine), key_space=n, radius=radii[mine],
                         velocity=u, density=np.full(len(pos), self.rho_a))
        return vel

    def _write(self, state, work, candidates, lay, momentum):
        """Collective: set the owned leaf cells of `candidates` (flat indices) whose value in
        `work` differs from phi, reseed there, give the grid `momentum`; returns the change of
        the level set's air (the smeared measure of the changed cells). PETSc log event
        `conversion_write`."""
        with log_event("conversion_write"):
            return self._write_cells(state, work, candidates, lay, momentum)

    def _write_cells(self, state, work, candidates, lay, momentum):
        comm = self.grid.comm
        iface, phi = self.iface, self.iface.phi_leaf
        shape = phi.owned.shape
        kji = np.unravel_index(candidates, shape)
        old = phi.owned[kji]
        new = work.owned_values(candidates)
        moved = new != old
        if not comm.allreduce(int(moved.any())):
            return 0.0
        kji = tuple(c[moved] for c in kji)
        old, new = old[moved], new[moved]
        change = self._sum((float(heaviside_water(old, self.h).sum())
                            - float(heaviside_water(new, self.h).sum())) * self.h**self.dim)
        beta_old = iface.face_coefficients(self.rho_w, self.rho_a, self.rule)
        cells = np.stack(kji[::-1], axis=1) + np.array(lay.own_start, dtype=np.int64)
        iface.set_phi(cells, new)
        beta_new = iface.face_coefficients(self.rho_w, self.rho_a, self.rule)
        self._give_momentum(state, beta_old, beta_new, momentum)
        if iface.markers is not None:  # the changed cells and one cell around them
            lo = [max(int(c.min()) - 1, 0) if len(c) else 0 for c in kji]
            hi = [min(int(c.max()) + 2, n) if len(c) else 0 for c, n in zip(kji, shape)]
            changed = np.zeros([b - a for a, b in zip(lo, hi)], dtype=bool)
            changed[tuple(c - a for c, a in zip(kji, lo))] = True
            iface.reseed(_dilate(changed, self.dim), state.step, lo[::-1])
        return change

    def _give_momentum(self, state, beta_old, beta_new, momentum):
        """Collective: add momentum (3,) to the faces whose 1/rho changed (module docstring)."""
        g, vel = self.grid, state.velocity
        faces, mass = [], np.zeros(3)
        for d in range(g.dim):
            lay = g.faces[d]
            own = lay.owned
            moved = beta_old[d][own] != beta_new[d][own]
            if not g.periodic[d]:  # the wall faces belong to the boundary conditions
                idx = np.arange(lay.own_start[d], lay.own_start[d] + lay.own_shape[d])
                shape = [1, 1, 1]
                shape[2 - d] = len(idx)
                moved &= ((idx > 0) & (idx < g.n[d])).reshape(shape)
            faces.append(moved)
            mass[d] = float((moved / beta_new[d][own]).sum()) * g.cell_volume
        total = np.empty(3)
        g.comm.Allreduce(mass, total, op=_mpi().SUM)
        for d in range(g.dim):
            if total[d] > 0:
                vel[d].owned[faces[d]] += momentum[d] / total[d]
        vel.update_ghosts()

    # -- helpers ---------------------------------------------------------------------------
    def _redistance(self, block, region, box):
        """Collective: the cells of `region` (bool, the ghosted leaf block's shape, True only
        in `box`, (z, y, x) slices) of `block` redistanced in place by the level-set stage's
        reinitialisation (its band, order and interface rule), restricted to them: eq. 14's
        merge becomes what the next step's reinitialisation would make of it
        (`transfer.write_clusters`, `redistance`). Only the box and the reinitialisation's
        reach around it (the ghost width) are copied and visited: the same values as the
        whole block's (`Reinitializer.reinitialize`'s box), at the cost of the box."""
        if self._scratch is None:
            self._scratch = self.leaf.new_field("conversion_scratch", self.leaf.cells)
            self._region = np.zeros(block.shape, np.uint8)  # zero outside the call's box
        f, mask, g = self._scratch, self._region, self.leaf.ghost
        wide = tuple(slice(max(s.start - g, 0), min(s.stop + g, n))
                     for s, n in zip(box, block.shape))
        f.data[wide] = block[wide]
        here = region[box]
        mask[box] = here
        for _ in range(REDISTANCE_PASSES):
            self.reinit.reinitialize(f, keep_interface=self.keep_interface, active=(1, mask),
                                     box=box)
        mask[box] = 0
        block[box][here] = f.data[box][here]

    def _pockets(self):
        return find_pockets(self.iface.phi_leaf, self.open_faces)

    def _owned_cell(self, pos):
        """(i, j, k) local owned leaf cells of positions (clipped into the owned block)."""
        lay = self.leaf.cells
        out = []
        for d in range(3):
            if d >= self.dim:
                out.append(np.zeros(len(pos), dtype=np.int64))
                continue
            c = np.floor((pos[:, d] - self.leaf.origin[d]) / self.h).astype(np.int64)
            out.append(np.clip(c - lay.own_start[d], 0, lay.own_shape[d] - 1))
        return out

    def _bubble_air(self):
        return self._sum(float(bubble_air(self.bubbles["radius"], self.dim).sum()))

    def _sum(self, value):
        comm = self.grid.comm
        return comm.allreduce(value) if comm.size > 1 else value

    def _measure(self, state, step, bubble_air_now):
        meta = state.meta
        out = {k: step.get(k, 0.0) for k in KEYS}
        out["pockets"] = meta["conversion_pockets"]
        out["pocket_air"] = meta["conversion_pocket_air"]
        out["bubble_air"] = bubble_air_now
        for key in TOTALS:
            out[key] = meta[f"conversion_{key}"]
        out["entrained_air"] = (out["pocket_air"] + bubble_air_now + out["burst_air_total"]
                                + out["vented_air_total"])
        for key in ("searched", "pockets", "burst", "absorbed", "to_levelset", "refused",
                    "to_bubbles",
                    "to_levelset_total", "to_bubbles_total", "absorbed_total", "burst_total"):
            out[key] = int(out[key])
        return out

    def figures(self):
        return self._figures


class _Work:
    """The conversion's working copy of phi_leaf's ghosted block, made on the first write (a
    step that converts nothing copies nothing)."""

    def __init__(self, phi, owned):
        self.phi, self.owned, self.data = phi, owned, None

    def block(self):
        if self.data is None:
            self.data = self.phi.data.copy()
        return self.data

    def owned_values(self, cells):
        """The values at flat owned indices (phi's where nothing was written)."""
        src = self.phi.owned if self.data is None else self.data[self.owned]
        return src[np.unravel_index(cells, src.shape)]

    def set_owned(self, cells, value):
        view = self.block()[self.owned]
        view[np.unravel_index(cells, view.shape)] = value


def _pocket_cells(labels, phi, pockets, dim, h):
    """(flat indices, pocket number) of the owned cells of the pockets `pockets` (sorted
    labels) and of the water cells of the smeared band (labels WATER, phi > -HALF_WIDTH h) one
    face step beyond them within the block; a band cell next to several of them goes to the
    first (the order in which one pocket after the other would have taken it)."""
    flat = labels.reshape(-1)
    cand = np.flatnonzero(flat >= 0)
    where = np.minimum(np.searchsorted(pockets, flat[cand]), len(pockets) - 1)
    mine = pockets[where] == flat[cand]
    cells, owner = cand[mine], where[mine]
    shape = labels.shape
    kji = np.unravel_index(cells, shape)
    strides = (shape[1] * shape[2], shape[2], 1)
    near, near_owner = [], []
    for a in range(3 - dim, 3):
        for step in (-1, 1):
            inside = (kji[a] + step >= 0) & (kji[a] + step < shape[a])
            near.append(cells[inside] + step * strides[a])
            near_owner.append(owner[inside])
    near, near_owner = np.concatenate(near), np.concatenate(near_owner)
    band = (flat[near] == WATER) & (phi[np.unravel_index(near, shape)] > -HALF_WIDTH * h)
    near, near_owner = near[band], near_owner[band]
    order = np.lexsort((near_owner, near))
    near, near_owner = near[order], near_owner[order]
    first = np.ones(len(near), dtype=bool)
    first[1:] = near[1:] != near[:-1]
    return np.concatenate([cells, near[first]]), np.concatenate([owner, near_owner[first]])


def _near_open(labels, shape, owned):
    """The ghosted block's cells (shape) whose owned label is OPEN (the open air and its
    smeared band; ghosts False)."""
    out = np.zeros(shape, dtype=bool)
    out[owned] = labels == OPEN
    return out


def _sums(index, weights, n):
    """np.bincount(index, weights, n) as float64 also when `index` is empty: numpy returns
    int64 zeros then, and a rank that owns none of the cells passed that buffer to an
    Allreduce whose other ranks passed float64 (MPI does not check): the sums came back as
    garbage on some ranks, the hold's bisection and its table parted, and in make demo's 2-rank
    pour one rank turned 3 pockets into bubbles while the other had none (the hang of session 8,
    docs/conversion.md)."""
    return np.bincount(index, weights, n).astype(np.float64, copy=False)


def _air_fraction(work, mask, h):
    """The smeared air fraction of the owned cells of `mask` in `work` (C order)."""
    return 1.0 - heaviside_water(work.owned_values(np.flatnonzero(mask)), h)


def _components(pairs):
    """The groups of pockets then and now (rows (label then, label now) of the cells they
    share, the same on every rank) joined through shared cells: ({"old": group of each
    pocket then, "now": of each pocket now}, the labels then, the labels now), groups
    numbered by their smallest pocket of then."""
    olds, io = np.unique(pairs[:, 0], return_inverse=True)
    nows, jn = np.unique(pairs[:, 1], return_inverse=True)
    c_old = np.arange(len(olds))
    while True:  # min-label propagation over the bipartite graph (a few rounds: pockets)
        c_now = np.full(len(nows), len(olds))
        np.minimum.at(c_now, jn, c_old[io])
        c = c_old.copy()
        np.minimum.at(c, io, c_now[jn])
        if np.array_equal(c, c_old):
            return {"old": c_old, "now": c_now}, olds, nows
        c_old = c


def _cells(labels):
    """pocket_class from the pockets' labels: WATER_CELL, OPEN_CELL, or POCKET_CELL + the
    pocket's label (exact in a float64 up to 2^53 cells)."""
    return np.where(labels >= 0, POCKET_CELL + labels, np.where(labels == OPEN, OPEN_CELL,
                                                                 WATER_CELL))


def _held(table):
    """meta "conversion_held": (label, air) of each pocket, what the hold keeps it at."""
    return np.stack([table["label"].astype(float), table["volume"]], axis=1)


def _classes(labels):
    """WATER_CELL, OPEN_CELL or POCKET_CELL of every cell from the pockets' labels."""
    return np.where(labels >= 0, POCKET_CELL, np.where(labels == OPEN, OPEN_CELL, WATER_CELL))


def _unpack(ps):
    """positions, radius, velocity, id of a hand-over set (empty arrays for None)."""
    if ps is None or not ps.count:
        return np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), np.zeros(0, np.int64)
    a = ps.attributes
    return (ps.positions, np.asarray(a["radius"], float), np.asarray(a["velocity"], float),
            np.asarray(a["id"], np.int64))


def _gather(comm, ids, labels, pos, radius, velocity):
    """The absorbed bubbles of every rank on every rank, sorted by id."""
    local = {"id": ids, "label": labels, "position": pos, "radius": radius, "velocity": velocity}
    parts = comm.allgather(local) if comm.size > 1 else [local]
    out = {k: np.concatenate([p[k] for p in parts]) for k in local}
    order = np.argsort(out["id"], kind="stable")
    return {k: v[order] for k, v in out.items()}


def _dilate(mask, dim):
    """mask grown by one cell across faces (within the block)."""
    out = mask.copy()
    for a in range(3 - dim, 3):
        n = mask.shape[a]
        if n < 2:
            continue
        lo, hi = [slice(None)] * 3, [slice(None)] * 3
        lo[a], hi[a] = slice(0, n - 1), slice(1, n)
        out[tuple(lo)] |= mask[tuple(hi)]
        out[tuple(hi)] |= mask[tuple(lo)]
    return out
