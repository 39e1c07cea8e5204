#!/bin/bash
# The paper-condition verdict, stage by stage as PLAN.md fixes them: the pilot's learning curves (1), the
# budget they set (2), the main grid on fresh seeds (3), the paper-exact arm (4), then the report.
# Every run reads the pinned settings (settings.json, paper-exact.json: pin.py); nothing here depends
# on a default. Resumable: run it again after an interruption; a finished run is skipped, a cut one goes
# on from its checkpoint, an evaluation is cached by its checkpoint's digest. Seed-major within each
# stage, so that a cut leaves the heads with the same seeds; stages 3 and 4 train and evaluate one seed
# at a time, so that a cut leaves those seeds evaluated. Stage 5 (the scenario settings on fresh seeds)
# is run_scenarios.sh.
#   bash docs/results/paper-condition/run.sh            # everything still to do
#   STAGES="1 2" bash docs/results/paper-condition/run.sh  # only these stages
#   ONLY_REPORT=1 bash docs/results/paper-condition/run.sh  # redraw what is there; train nothing
set -euo pipefail
cd "$(dirname "$0")/../../.."
NCPDOOM=${NCPDOOM:-.venv/bin/ncpdoom}
PY=${PY:-.venv/bin/python}
OUT=docs/results/paper-condition
STAGES=${STAGES:-1 2 3 4}
PILOT=6000   # P, learner updates
EVAL_SEED=31000  # stages 3 and 4: fresh evaluation seeds, 31000-31004
common=(--actors 2 --eval-frame-source paper --set monitor.http_port=0)
all=ncp,cfc,lstm,gru,rnn,rowwise
paper=ncp,gru,lstm,rnn

wants() { [[ " $STAGES " == *" $1 "* ]]; }

pilot() {  # $1: the pilot's length in learner updates
  $NCPDOOM compare --config $OUT/settings.json --models $all --first-seed 1000 --seeds 2 \
    --max-updates "$1" --curve-every 500 --curve-tests 1 --curve-episodes 30 \
    --plateau-tolerance 0.03 --plateau-points 3 --tests 1 --episodes 30 --eval-seed 30000 \
    --out $OUT/pilot "${common[@]}"
}

budget() {  # stage 2's rule on the pilot; extends the pilot once to 2P if a head has no plateau yet
  local b
  b=$($PY -m services.experiments.paper_report $OUT --budget $PILOT)
  if [[ $b == extend ]]; then
    pilot $((2 * PILOT))
    b=$($PY -m services.experiments.paper_report $OUT --budget $((2 * PILOT)) --last)
  fi
  echo "$b"
}

budget_field() { $PY -c "import json; print(json.load(open('$OUT/pilot/budget.json'))['$1'])"; }

grid() {  # $1: config, $2: heads, $3: first seed, $4: seeds, $5: folder. One seed at a time, evaluated
  # before the next starts, so that a cut stage leaves finished, evaluated seeds.
  local seed
  for ((seed = $3; seed < $3 + $4; seed++)); do
    $NCPDOOM compare --config "$1" --models "$2" --first-seed $seed --seeds 1 \
      --max-updates "$B" --eval-seed $EVAL_SEED --out "$5" "${common[@]}"
  done
}

main_report() {  # the main grid's folder report over all its seeds (evaluating what is not yet)
  $NCPDOOM compare --config $OUT/settings.json --models $all --first-seed 2000 --seeds 10 \
    --max-updates "$B" --eval-seed $EVAL_SEED --out $OUT/main --no-train "${common[@]}"
}

exact_report() {
  $NCPDOOM compare --config $OUT/paper-exact.json --models ncp,gru --first-seed 3000 --seeds 5 \
    --max-updates "$B" --eval-seed $EVAL_SEED --out $OUT/paper-exact --no-train "${common[@]}"
}

if [[ -n ${ONLY_REPORT:-} ]]; then  # the reports of the stages that have run, from what they left
  common+=(--only-report)
  if [[ -f $OUT/pilot/budget.json ]]; then
    pilot "$(budget_field pilot_updates)"
    B=$(budget_field updates)
    if [[ -d $OUT/main/runs ]]; then main_report; fi
    if [[ -d $OUT/paper-exact/runs ]]; then exact_report; fi
  elif [[ -d $OUT/pilot/runs ]]; then
    pilot $PILOT
  fi
  $PY -m services.experiments.paper_report $OUT --readme
  exit 0
fi

if wants 1; then pilot $PILOT; fi
if wants 2 || wants 3 || wants 4; then
  if [[ -f $OUT/pilot/budget.json ]] && ! wants 2; then
    B=$(budget_field updates)
  else
    B=$(budget)
  fi
  if ! [[ $B =~ ^[0-9]+$ ]]; then
    echo "run.sh: no budget yet ($OUT/pilot/budget.json: $B); run stage 2" >&2
    exit 1
  fi
  echo "run.sh: the budget is $B learner updates ($OUT/pilot/budget.json)"
fi
if wants 3; then
  # seeds 2000-2004 for all six heads, then 2005-2009 for the paper's four
  grid $OUT/settings.json $all 2000 5 $OUT/main
  grid $OUT/settings.json $paper 2005 5 $OUT/main
  main_report
fi
if wants 4; then
  grid $OUT/paper-exact.json ncp,gru 3000 5 $OUT/paper-exact
  exact_report
fi
$PY -m services.experiments.paper_report $OUT --readme
