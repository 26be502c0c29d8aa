"""Stage CPU seconds per step from a bench_step.py result (.json): rank 0's rows of each run,
means over step windows (bench_step's own table is the MPI max over steps 3-12 only).

    python bench/step_stages.py bench/results/step_60741cd_plume40k.json 3-12 3-6 8-12
"""

import json
import sys

STAGES = ("levelset", "bubbles", "conversion", "flow")


def main(path, *windows):
    with open(path) as f:
        runs = json.load(f)
    for window in windows or ("3-12",):
        first, last = (int(x) for x in window.split("-"))
        for name, run in runs.items():
            rows = [r for r in run["rows"] if first <= r["step"] <= last]

            def mean(key):
                return sum(r.get(key, 0.0) for r in rows) / len(rows)

            step = mean("cpu_step")
            parts = " ".join(f"{s} {mean(s + '.cpu'):.3f}" for s in STAGES)
            print(f"{name} steps {window}: step {step:.3f} {parts} "
                  f"(conversion {100 * mean('conversion.cpu') / step:.1f}%)")


if __name__ == "__main__":
    main(*sys.argv[1:])
