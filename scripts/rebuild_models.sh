#!/usr/bin/env bash
# Rebuild every committed artifact under models/ that depends on the image features,
# in dependency order: features, then the seed-0 teams trained on them.
# Needs the CIFAR-10 cache (`protocomm data import ...`); about 2 h on 2 CPU cores (the features 90-95 min).
#   scripts/rebuild_models.sh            # everything
#   scripts/rebuild_models.sh teams      # keep the features, retrain the teams
set -euo pipefail
cd "$(dirname "$0")/.."
protocomm=".venv/bin/protocomm"
captions="bench/data/captions-test.csv"
# Fresh CSVs: a sweep skips teams its CSV already holds, and would then save nothing.
out="runs/rebuild"
rm -rf "$out"

if [[ "${1:-all}" != "teams" ]]; then
    "$protocomm" features build
fi
# MADDPG: proto-bert, cont-bert and one-hot for each of the 24 holdouts (seed 0).
"$protocomm" sweep zero-shot --seeds 1 --methods cont-bert,proto-bert,onehot --save-teams \
    --captions "$captions" --out "$out/zero-shot.csv"
# The five human-study models, by MADDPG (the paper's) and by the direct trainer.
"$protocomm" sweep human-study --save-teams --out "$out/human-study.csv"
"$protocomm" sweep human-study --trainer direct --save-teams --out "$out/human-study-direct.csv"
# The direct trainer's proto-bert teams for the 24 holdouts, and the all-class team the
# listener API serves by default.
"$protocomm" sweep zero-shot --trainer direct --seeds 1 --methods proto-bert --save-teams \
    --captions "$captions" --out "$out/zero-shot-direct.csv"
"$protocomm" train --trainer direct --method proto-bert --seed 0 --captions "$captions"
