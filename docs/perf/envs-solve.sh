#!/bin/bash
# Time to solve basic (bench solve: up --actors 2 --eval-actor --until-score 70), NCP, one seed per run,
# interleaved: the tree before the per-scenario settings (9d0cefd), this tree at actor.envs=2, this tree at actor.envs=8.
#   git worktree add /tmp/before 9d0cefd
#   BEFORE_TREE=/tmp/before OUT=/tmp/solve bash docs/perf/envs-solve.sh
set -euo pipefail
before=${BEFORE_TREE:?set BEFORE_TREE to a worktree of 9d0cefd}
after=$(cd "$(dirname "$0")/../.." && pwd)
out=${OUT:?set OUT to a folder for the JSONs}
python=${PYTHON:-$after/.venv/bin/python}
mkdir -p "$out"
for seed in 0 1; do
  for v in before head2 head8; do
    case $v in
      before) tree=$before; extra=();;
      head2) tree=$after; extra=(--set actor.envs=2);;
      head8) tree=$after; extra=(--set actor.envs=8);;
    esac
    echo "== $v seed $seed $(date +%T) load $(cut -d' ' -f1 /proc/loadavg)"
    # PYTHONPATH: the processes `up` starts import this tree, not the editable install's
    (cd "$tree" && PYTHONPATH=$tree "$python" -m services.cli bench solve --models ncp --seeds 1 \
      --first-seed "$seed" --max-minutes 6 "${extra[@]}" --json "$out/$v-$seed.json" | tail -3)
  done
done
