#!/usr/bin/env bash
# Reproduces the recipe comparison in calc_core/MODEL_CARD.md. Logs and weights go to runs/.
#  1. three recipes on the same 6-minute budget (2 threads each, one after the other);
#  2. the two gentle contrastive recipes side by side, 1 thread each, 38 minutes — the second
#     of these is the shipped one (configs/calc_train.toml).
set -euo pipefail
mkdir -p runs
for r in paper denoise contrastive; do
  python -m calc_core train --config configs/calc_recipes/$r.toml --out-dir runs/recipes/$r \
    --max-minutes 6 > runs/recipes_$r.log 2>&1
done
python -m calc_core train --config configs/calc_recipes/contrastive_lr5e-5.toml > runs/contrastive_lr5e-5.log 2>&1 &
python -m calc_core train --config configs/calc_recipes/contrastive_lr1e-4.toml > runs/contrastive_lr1e-4.log 2>&1
wait
