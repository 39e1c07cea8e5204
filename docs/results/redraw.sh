#!/bin/bash
# Redraw every report and figure under docs/results/ from what is committed (`make results`): the
# evaluation JSONs, results.json files, episodes.csv(.gz) and final checkpoints. Nothing is trained;
# only `explain` plays episodes again, greedily from the committed agents (deterministic per seed).
#
# Not redrawn: the curves.png of the result sets made before the paper-condition experiment (compare/, compare-3min/,
# ncp-12min/, ncp-18min/, ncp-24min/, ncp-finetune/): their episodes.csv files were never committed,
# so those curves stay as drawn when the runs were trained. The videos (episode-clean.mp4) are not
# figures and are left as they are.
set -eu
cd "$(dirname "$0")/../.."
N=${NCPDOOM:-.venv/bin/ncpdoom}
PY=${PYTHON:-.venv/bin/python}
R=docs/results
all=ncp,cfc,lstm,gru,rnn,rowwise
old=(--set env.noise_sigma_max=60 --set env.frame_source=render --eval-frame-source render)

# The comparisons before the paper-condition experiment (noisy training, noise on the 160x120 gray render).
$N compare --only-report --models $all --seeds 3 --max-minutes 3 --out $R/compare-3min "${old[@]}"
$N compare --only-report --models $all --seeds 3 --max-minutes 6 --out $R/compare "${old[@]}"
for m in 12 18 24; do
  $N compare --only-report --models ncp --seeds 3 --max-minutes $m --out $R/ncp-${m}min "${old[@]}"
done
$N compare --only-report --models ncp --seeds 3 --max-minutes 24 --out $R/ncp-finetune "${old[@]}" \
  --set learn.lr=3e-4 --set explore.temperature_start=0.3
$PY $R/budget.py

# The paper's condition, the first pass: its four comparisons.
pc=(--max-updates 800 --max-minutes 8 --eval-frame-source paper --set env.frame_source=paper)
$N compare --only-report --models $all --seeds 3 --out $R/paper-condition/clean-train "${pc[@]}"
$N compare --only-report --models $all --seeds 3 --out $R/paper-condition/noisy-train "${pc[@]}" \
  --set env.noise_sigma_max=60
$N compare --only-report --models ncp --seeds 3 --out $R/paper-condition/clip-clean-train "${pc[@]}" \
  --set model.ltc_constraint=clip
$N compare --only-report --models ncp --seeds 3 --out $R/paper-condition/clip-noisy-train "${pc[@]}" \
  --set env.noise_sigma_max=60 --set model.ltc_constraint=clip
# The plan's stages that have run (pilot, main grid, paper-exact arm), then the report over them all.
ONLY_REPORT=1 NCPDOOM=$N PY=$PY bash $R/paper-condition/run.sh

# Single runs: the evaluation figures from their JSONs, Table 4 from their agents.
for d in ncp-3min ncp-noise-7min; do
  for e in eval-clean eval-sigma50; do
    $PY -m services.experiments.plots $R/$d/$e.json $R/$d/$e.png
  done
  $N explain --checkpoint $R/$d/latest.pt --out $R/$d/explain > $R/$d/explain.txt
done
$N explain --checkpoint $R/ncp-finetune/runs/ncp-s0/checkpoints/latest.pt --out $R/ncp-finetune/explain \
  > $R/ncp-finetune/explain.txt
$N explain --checkpoint $R/paper-condition/clean-train/runs/ncp-s0/checkpoints/latest.pt \
  --out $R/paper-condition/explain > $R/paper-condition/explain.txt
# The 30-minute grid on take_cover, seed 0 so far; the 6-minute grids keep no episodes.csv.
$N compare --only-report --scenario take_cover --models ncp,gru --seeds 1 --max-minutes 30 \
  --out $R/scenarios/take_cover/compare --set monitor.http_port=0
# The scenario runs: their training curves from the committed episodes.
$PY $R/scenarios/curves.py $R/scenarios/defend_the_center/ncp-30min $R/scenarios/defend_the_center/ncp-30min-envs8 $R/scenarios/defend_the_center/ncp-30min-seed-1 $R/scenarios/defend_the_center/ncp-30min-ammo-0.1-seed-1 $R/scenarios/defend_the_center/ncp-30min-ammo-0.1 $R/scenarios/defend_the_center/ncp-ammo-0.3 $R/scenarios/defend_the_center/ncp-ammo-0.3-seed-1 $R/scenarios/defend_the_center/ncp-ammo-0.3-seed-2 $R/scenarios/defend_the_center/ncp-30min-seed-3 $R/scenarios/defend_the_center/ncp-30min-seed-4 $R/scenarios/defend_the_center/ncp-30min-seed-5 $R/scenarios/health_gathering/ncp-15min $R/scenarios/health_gathering/ncp-30min-envs8 $R/scenarios/take_cover/ncp-12min $R/scenarios/defend_the_line/ncp-12min $R/scenarios/my_way_home/ncp-12min $R/scenarios/my_way_home/ncp-12min-reward-scale-10 $R/scenarios/my_way_home/ncp-12min-novelty $R/scenarios/my_way_home/ncp-30min-capacity-20000 $R/scenarios/my_way_home/gru-12min $R/scenarios/my_way_home/ncp-12min-temperature-0.005 $R/scenarios/my_way_home/ncp-30min-temperature-0.005 $R/scenarios/my_way_home/gru-12min-temperature-0.005 $R/scenarios/my_way_home/ncp-30min-frame-skip-8 $R/scenarios/my_way_home/ncp-15min-stored $R/scenarios/my_way_home/gru-15min-stored $R/scenarios/my_way_home/ncp-30min-stored $R/scenarios/my_way_home/ncp-30min-seed-1 $R/scenarios/my_way_home/ncp-30min-seq-20-n-step-10 $R/scenarios/deadly_corridor/ncp-12min $R/scenarios/predict_position/ncp-12min $R/scenarios/health_gathering_supreme/ncp-12min
# The stored scenario settings on fresh seeds (their compare reports as run_scenarios.sh makes them,
# then the README's table).
for s in defend_the_center my_way_home health_gathering; do
  if [[ -d $R/scenarios/$s/fresh-seeds/runs ]]; then
    $N compare --scenario $s --first-seed 7000 --seeds 3 --models ncp --max-minutes 30 --eval-seed 32000 \
      --actors 2 --set monitor.http_port=0 --out $R/scenarios/$s/fresh-seeds --only-report
  fi
done
$PY $R/scenarios/fresh_seeds.py
echo "redraw: done"
