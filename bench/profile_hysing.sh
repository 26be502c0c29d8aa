#!/bin/sh
# The whole Hysing case 1 run of `python scripts/hysing_ingredients.py --cells 40 baseline`
# (its per-variant process: start-up, set-up, 420 steps, frames) under cProfile, with PETSc's
# -log_view split by the log stages of core/profiling.py (levelset, flow; Main Stage: the rest).
#
#     sh bench/profile_hysing.sh OUTDIR [CELLS]      # 1 rank; run from the checkout
#
# Writes OUTDIR/run.prof and OUTDIR/log_view.txt and prints the stage summary and the
# functions by own and by cumulative time (cProfile inflates small Python functions: read it
# for where the time goes, time changes without it).
set -e
out=${1:?usage: sh bench/profile_hysing.sh OUTDIR [CELLS]}
cells=${2:-40}
py=${PYTHON:-python}
mkdir -p "$out"
PETSC_OPTIONS="-log_view :$out/log_view.txt" "$py" -m cProfile -o "$out/run.prof" \
    scripts/hysing_ingredients.py --one --cells "$cells" baseline | cut -c1-300
sed -n '/Summary of Stages/,/^$/p' "$out/log_view.txt" | sed -n '1,8p'
"$py" -c "import pstats, sys
for key in ('tottime', 'cumulative'):
    pstats.Stats(sys.argv[1]).sort_stats(key).print_stats(40)" "$out/run.prof"
