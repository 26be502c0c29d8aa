"""Which part of the level set's step takes the pockets' air (docs/conversion.md, "Session 9
(helper hang)"): a run resumed from a checkpoint, the particle level set's sub-steps and the
conversion stage wrapped, and after each the pockets' smeared air (`find_pockets`' table,
summed; the conversion's measure) and their number, step by step.

    mpirun -n 2 .venv/bin/python bench/pocket_erosion.py CHECKPOINT OUT --steps 10 [--set KEY=VALUE ...]

Prints one row a step: the change of the pockets' air (cm^3) across advect_phi, the first
marker correction, the reinitialisation, the second correction, the hand-over and reseed
(the rest of the level-set stage), the bubble stage and the flow between (other), and the
conversion stage (its hold and conversions)."""

import argparse

PARTS = ("advect", "correct", "reinit", "correct2", "rest", "other", "conversion")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("checkpoint")
    p.add_argument("out")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--set", action="append", default=[])
    a = p.parse_args()
    from hybrid_mp import api
    from hybrid_mp.app import driver
    from hybrid_mp.interface.pockets import find_pockets
    from hybrid_mp.stack import init_petsc

    init_petsc()
    restart = driver.find_restart(a.checkpoint)
    config = driver.resolve_config(None, restart, sets=a.set)
    run = api.Run(config, a.out, restart=restart)
    st = {s.name: s for s in run.sim.stages}
    ls, conv = st["levelset"], st["conversion"]
    phi = run.state.interface.phi_leaf
    comm = run.comm
    row = {}
    last = [None]

    def air():
        t = find_pockets(phi, conv.open_faces).table
        return float(t["volume"].sum()), len(t)

    def mark(name):
        v, n = air()
        row[name] = v - last[0]
        row["n"] = n
        last[0] = v

    def wrap(obj, attr, name):
        f = getattr(obj, attr)

        def g(*args, **kw):
            out = f(*args, **kw)
            mark(name)
            return out
        setattr(obj, attr, g)

    wrap(ls, "advect_phi", "advect")
    n_correct = [0]
    correct = ls._correct

    def counted(*args, **kw):
        out = correct(*args, **kw)
        n_correct[0] += 1
        mark("correct" if n_correct[0] == 1 else "correct2")
        return out
    ls._correct = counted
    wrap(ls, "reinit_phi", "reinit")
    step_ls = ls.step

    def ls_step(*args, **kw):
        n_correct[0] = 0
        out = step_ls(*args, **kw)
        mark("rest")
        return out
    ls.step = ls_step
    step_conv = conv.step

    def conv_step(*args, **kw):
        mark("other")
        out = step_conv(*args, **kw)
        mark("conversion")
        return out
    conv.step = conv_step
    last[0] = air()[0]
    totals = dict.fromkeys(PARTS, 0.0)
    if comm.rank == 0:
        print("step  t      pockets  " + "  ".join(f"{k:>10s}" for k in PARTS) + "   (cm^3)")
    for _ in range(a.steps):
        row.clear()
        run.advance(1)
        for k in PARTS:
            totals[k] += row.get(k, 0.0)
        if comm.rank == 0:
            print(f"{run.step:4d}  {run.time:.4f}  {row['n']:5d}  "
                  + "  ".join(f"{row.get(k, 0.0) * 1e6:10.3f}" for k in PARTS))
    if comm.rank == 0:
        print("sum                 " + "  ".join(f"{totals[k] * 1e6:10.3f}" for k in PARTS))
        print("held_air_total (run) " + f"{conv.figures()['held_air_total'] * 1e6:.3f} cm^3")
    run.close()


if __name__ == "__main__":
    main()
