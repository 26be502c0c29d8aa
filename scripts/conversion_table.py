"""The conversion's air accounting of runs side by side, from their diagnostics.csv.

    python scripts/conversion_table.py RUN_ON RUN_OFF [--every 0.05]

Prints, at every `--every` seconds of simulated time (the first row at or after it): bubbles
alive in each run; for RUN_ON (conversion.enabled = true) the pockets' air, the bubbles' air,
the air burst so far, the pockets' air vented to the open air so far, the entrained total
(conversion.entrained_air), the conversions so far each way; then per run the steps, the wall
seconds of the steps and the share of the bubble and conversion stages, and RUN_ON's
entrained-air budget: the air at the start + what the bubble stage created (escaped markers)
+ what the level set pinched off (formed) + the smeared band's air that pockets turned into
bubbles took beyond their labels (band) against what the pockets and bubbles hold plus what
burst and vented; the difference is what the level set made or lost in the pockets
(conversion.levelset_air_total), the drift, given as a share of the air that came in; then the
drift at every `--every` seconds, with the air conversion.hold put back so far
(conversion.held_air_total; not the drift a run without the hold would have: the held pockets
are eroded again and again).
"""

import argparse
import csv
from pathlib import Path


def rows(run):
    with open(Path(run) / "diagnostics.csv") as f:
        return list(csv.DictReader(f))


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("on")
    p.add_argument("off")
    p.add_argument("--every", type=float, default=0.05)
    args = p.parse_args()
    on, off = rows(args.on), rows(args.off)

    def at(table, t):
        return next((r for r in table if float(r["time"]) >= t - 1e-12), table[-1])

    print("| t (s) | bubbles (off) | bubbles (on) | pocket air (cm^3) | bubble air | burst so far "
          "| vented so far | entrained | to level set so far | to bubbles so far | absorbed so far |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    t, end = 0.0, min(float(on[-1]["time"]), float(off[-1]["time"]))
    while t <= end + 1e-12:
        a, b = at(on, t), at(off, t)
        cm3 = 1e6
        print(f"| {float(a['time']):.3f} | {b['bubbles.alive']} | {a['bubbles.alive']} | "
              f"{float(a['conversion.pocket_air']) * cm3:.3f} | "
              f"{float(a['conversion.bubble_air']) * cm3:.3f} | "
              f"{float(a['conversion.burst_air_total']) * cm3:.3f} | "
              f"{float(a.get('conversion.vented_air_total') or 'nan') * cm3:.3f} | "
              f"{float(a['conversion.entrained_air']) * cm3:.3f} | "
              f"{a['conversion.to_levelset_total']} | {a['conversion.to_bubbles_total']} | "
              f"{a['conversion.absorbed_total']} |")
        t += args.every
    print()
    for name, table in (("off", off), ("on", on)):
        steps = table[1:]
        wall = sum(float(r["wall_step"]) for r in steps)
        bub = sum(float(r["bubbles.wall"]) for r in steps)
        conv = sum(float(r.get("conversion.wall") or 0.0) for r in steps)
        peak = max(int(r["bubbles.alive"]) for r in table)
        print(f"{name}: {len(steps)} steps, {wall:.1f} s of steps, bubble stage {bub:.1f} s "
              f"({100 * bub / wall:.1f}%), conversion stage {conv:.1f} s ({100 * conv / wall:.1f}%),"
              f" most bubbles {peak}")
    last = on[-1]
    created = float(last["conversion.created_air_total"])
    held = (float(last["conversion.pocket_air"]) + float(last["conversion.bubble_air"])
            + float(last["conversion.burst_air_total"]))
    print(f"on: air the bubble stage created {created * 1e6:.4f} cm^3; pockets + bubbles + burst at "
          f"the end {held * 1e6:.4f} cm^3 (pockets {float(last['conversion.pocket_air']) * 1e6:.4f}); "
          f"conversion air error over the run {float(last['conversion.air_error_total']) * 1e6:.2e} "
          f"cm^3 ({float(last['conversion.to_levelset_air_total']) * 1e6:.4f} cm^3 to the level set, "
          f"{float(last['conversion.to_bubbles_air_total']) * 1e6:.4f} cm^3 to bubbles)")
    if "conversion.levelset_air_total" in last:
        first = on[0]
        start = float(first["conversion.pocket_air"]) + float(first["conversion.bubble_air"])
        formed = float(last["conversion.formed_air_total"])
        band = float(last.get("conversion.band_air_total") or 0.0)
        vented = float(last["conversion.vented_air_total"])
        drift = float(last["conversion.levelset_air_total"])
        came = start + created + formed + band
        print(f"on: budget: at the start {start * 1e6:.4f} + created {created * 1e6:.4f} + formed "
              f"by the level set {formed * 1e6:.4f} + band air the pockets turned into bubbles "
              f"took {band * 1e6:.4f} = {came * 1e6:.4f} cm^3 came in; pockets + "
              f"bubbles + burst + vented {vented * 1e6:.4f} = "
              f"{float(last['conversion.entrained_air']) * 1e6:.4f} cm^3; the level set's "
              f"change of the pockets' air {drift * 1e6:+.4f} cm^3 = {100 * drift / came:+.2f}% "
              f"of what came in (goal: within 2%)")
        print()
        print("| t (s) | came in (cm^3) | drift (cm^3) | drift | put back by conversion.hold so far "
              "(cm^3) |")
        print("|---|---|---|---|---|")
        t = args.every
        while t <= float(on[-1]["time"]) + 1e-12:
            a = at(on, t)
            came = start + sum(float(a.get(f"conversion.{k}_air_total") or 0.0)
                               for k in ("created", "formed", "band"))
            drift = float(a["conversion.levelset_air_total"])
            hold = float(a.get("conversion.held_air_total") or 0.0)
            share = (lambda x: f"{100 * x / came:+.2f}%" if came > 0 else "-")
            print(f"| {float(a['time']):.3f} | {came * 1e6:.1f} | {drift * 1e6:+.1f} | "
                  f"{share(drift)} | {hold * 1e6:+.1f} |")
            t += args.every


if __name__ == "__main__":
    main()
