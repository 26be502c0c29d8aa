#!/bin/sh
# Hysing case 1 (`python scripts/hysing_ingredients.py --cells CELLS baseline`, the whole
# process: start-up, set-up, the run, frames) on another tree's src and on this one,
# alternating, ROUNDS times, each timed by /usr/bin/time (wall and CPU s), with the load
# average between. On a shared machine compare the CPU seconds, or the two trees' walls
# within one round.
#
#     sh bench/hysing_before_after.sh OLD/src [ROUNDS] [CELLS]   # OLD: git archive REV src run
#
# OLD/src/hybrid_mp/run must reach the scenes (a link to ../../run, as in the checkout).
set -e
old=${1:?usage: sh bench/hysing_before_after.sh OLD/src [ROUNDS] [CELLS]}
rounds=${2:-2}
cells=${3:-40}
py=${PYTHON:-python}
echo "# baseline $(cd "$old/.." && pwd); this $(git rev-parse --short HEAD); PMIX_MCA_psec=${PMIX_MCA_psec:-unset}"
i=0
while [ "$i" -lt "$rounds" ]; do
    i=$((i + 1))
    for tree in baseline this; do
        uptime
        if [ "$tree" = baseline ]; then path=$old; else path=$(pwd)/src; fi
        echo "# round $i, $tree: python scripts/hysing_ingredients.py --cells $cells baseline"
        PYTHONPATH=$path /usr/bin/time -f "$tree: wall %e s cpu %U+%S s" \
            "$py" scripts/hysing_ingredients.py --cells "$cells" baseline 2>&1 | sed -n '3p;$p'
    done
done
uptime
