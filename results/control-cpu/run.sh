#!/bin/bash
# Issue 18's `cpu` protocol as it runs here: resumable cell by cell, and this folder is its --out, so the cells
# finished in one session (their result.json, committed) are not run again in the next. From the repository root.
# The models are those of the three-task demo with grounded plans and all four methods (its train phase makes
# both: the model and the captions-only model of the no-cot variant):
#   embodiedgpt demo --scale standard --out runs/demo-cpu \
#       --set 'tasks=["drawer-open-v3","button-press-topdown-v3","hammer-v3"]' \
#       --set 'variants=["embodiedgpt","no-closed-loop","no-cot","r3m"]' --set plan_steps=90 --set resnet_size=64
# (a model trained on another machine has other digests: its cells start over)
# weights.json keeps the digest of both models: cells of other weights are refused with an error, never mixed.
# --num-envs 10: the preset steps 5 envs at once; 10 give the encoders batches twice as large (how cells run,
# not what they measure: a benchmark resumes with another number)
set -eu
model=${MODEL:-runs/demo-cpu/model}
captions=${CAPTION_MODEL:-runs/demo-cpu/caption_model}
nohup nice -n 15 .venv/bin/embodiedgpt control benchmark --suite metaworld --protocol cpu \
    --model "$model" --caption-model "$captions" --num-envs 10 --out results/control-cpu >> runs/control-cpu.log 2>&1 &
echo 19 > "/proc/$!/autogroup" 2>/dev/null || true  # the kernel schedules sessions as units: nice alone is not enough
echo "started $!; progress: tail -f runs/control-cpu.log; tables so far: add --report-only to the same command"
