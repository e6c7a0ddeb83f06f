#!/bin/bash
# The multitask kitchen result (issue 18, beyond the paper), from the repository root, resumable at both steps:
# the kitchen demo (its own grounded pre-training on the five kitchen tasks, then one policy per method on all
# five, seed 0: demo/ holds its report), then the same benchmark folder grown to 3 seeds (this folder's tables).
set -eu
.venv/bin/embodiedgpt demo --scale kitchen --out runs/demo-kitchen
.venv/bin/embodiedgpt control benchmark --suite kitchen --config runs/demo-kitchen/control/config.json --seeds 3 \
    --out runs/demo-kitchen/control
cp runs/demo-kitchen/control/{results.json,weights.json,table.md,table.csv,success_kitchen_25demos.png} results/kitchen-multitask/
