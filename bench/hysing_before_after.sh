#!/bin/sh
# Hysing case 1 (`python scripts/hysing_ingredients.py --cells CELLS baseline`, the whole
# process: start-up, set-up, the run, frames) on another tree's src and on this one,
# alternating, ROUNDS times, each timed by /usr/bin/time (wall and CPU s), with the load
# average between. On a shared machine compare the CPU seconds, or the two trees' walls
# within one round.
#
#     sh bench/hysing_before_after.sh OLD/src [ROUNDS] [CELLS] [--set KEY=VALUE ...]
#                                                  # OLD: git archive REV src run scripts
#     sh bench/hysing_before_after.sh OLD/src 5 40 --set time.t_end=0.0075 --set output.frames=1
#                                                  # one step: the start-up and the exit alone
#
# OLD/src/hybrid_mp/run must reach the scenes (a link to ../../run, as in the checkout); the
# baseline runs OLD/scripts/hysing_ingredients.py if there is one (its parent process's
# imports are part of the time), else this checkout's.
set -e
old=${1:?usage: sh bench/hysing_before_after.sh OLD/src [ROUNDS] [CELLS]}
rounds=${2:-2}
cells=${3:-40}
[ $# -ge 3 ] && shift 3 || shift $#
py=${PYTHON:-python}
echo "# baseline $(cd "$old/.." && pwd); this $(git rev-parse --short HEAD); PMIX_MCA_psec=${PMIX_MCA_psec:-unset}"
i=0
while [ "$i" -lt "$rounds" ]; do
    i=$((i + 1))
    for tree in baseline this; do
        uptime
        script=scripts/hysing_ingredients.py
        if [ "$tree" = baseline ]; then
            path=$old
            [ -f "$old/../$script" ] && script=$old/../$script
        else
            path=$(pwd)/src
        fi
        echo "# round $i, $tree: python $script --cells $cells baseline $*"
        PYTHONPATH=$path /usr/bin/time -f "$tree: wall %e s cpu %U+%S s" \
            "$py" "$script" --cells "$cells" baseline "$@" 2>&1 | sed -n '3p;$p'
    done
done
uptime
