#!/bin/bash
# The first pass (stage 0 of PLAN.md, before the plan): every head trained clean (A) and on noise (B) for the same
# number of learner updates on the paper's state, tested clean and at sigma 50 on the paper's state; the
# NCP also with the paper's clip constraint. Seed by seed, so that a cut leaves every condition with the
# same seeds. Resumable: rerunning skips what is done. Then the report:
#   python -m services.experiments.paper_report  (run.sh runs the plan's stages)
set -eu
cd "$(dirname "$0")/../../.."
NCPDOOM=${NCPDOOM:-.venv/bin/ncpdoom}
OUT=docs/results/paper-condition
common=(--max-updates 800 --max-minutes 8 --eval-frame-source paper --set env.frame_source=paper
        --set monitor.http_port=0)
heads=ncp,cfc,lstm,gru,rnn,rowwise
for seeds in 1 2 3; do
  $NCPDOOM compare --models $heads --seeds $seeds --out $OUT/clean-train "${common[@]}"
  $NCPDOOM compare --models ncp --seeds $seeds --out $OUT/clip-clean-train "${common[@]}" \
    --set model.ltc_constraint=clip
  $NCPDOOM compare --models $heads --seeds $seeds --out $OUT/noisy-train "${common[@]}" \
    --set env.noise_sigma_max=60
  $NCPDOOM compare --models ncp --seeds $seeds --out $OUT/clip-noisy-train "${common[@]}" \
    --set env.noise_sigma_max=60 --set model.ltc_constraint=clip
done
.venv/bin/python -m services.experiments.paper_report "$OUT"
