#!/usr/bin/env bash
# Reproduces the recipe comparison in calc_core/MODEL_CARD.md: each recipe on the same short
# wall-time budget, then the shipped recipe on the full budget. Logs go to runs/.
set -euo pipefail
minutes=${RECIPE_MINUTES:-6}
for r in paper denoise contrastive; do
  python -m calc_core train --config configs/calc_recipes/$r.toml --out-dir runs/recipes/$r \
    --max-minutes "$minutes" > runs/recipes_$r.log 2>&1
done
python -m calc_core train --config configs/calc_train.toml > runs/calc_train.log 2>&1
