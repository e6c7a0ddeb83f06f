#!/bin/bash
# Issue 18's `cpu` protocol as it runs here: resumable, so running this again continues where it stopped.
# From the repository root; the model folders are a demo's (`make demo --set 'variants=["embodiedgpt",
# "no-closed-loop","no-cot","r3m"]'` also trains the captions-only model of the no-cot variant).
set -eu
model=${MODEL:-runs/demo/model}
captions=${CAPTION_MODEL:-runs/demo/caption_model}
nohup nice -n 15 .venv/bin/embodiedgpt control benchmark --suite metaworld --protocol cpu \
    --model "$model" --caption-model "$captions" --out runs/control-cpu >> runs/control-cpu.log 2>&1 &
echo 19 > "/proc/$!/autogroup" 2>/dev/null || true  # the kernel schedules sessions as units: nice alone is not enough
echo "started $!; progress: tail -f runs/control-cpu.log; tables so far: add --report-only to the same command"
