#!/usr/bin/env bash
# Issue 21's GPU figures, prepared for a session that is lent a GPU machine (the device tool): run from the
# repository root there, where python3 holds a CUDA PyTorch and transformers, with this package from src/:
#
#     bash benchmarks/gpu_check.sh            # the tables go to $OUT when it is set, else to ./gpu-check/
#
# The paper-size decode (bench_paper_decode.py --device cuda: 7.9 B parameters, bf16, batch 1, against the GPU's
# copy bandwidth). The control loop has no device option yet (its policy runs on CPU), so it is not here.
# Not yet run on a GPU: this project's sessions have not been lent one since it was written.
set -euo pipefail
out=${OUT:-gpu-check}
mkdir -p "$out"
export PYTHONPATH=src PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/gpu.csv"
python3 -c "import torch, transformers; print('torch', torch.__version__, 'transformers', transformers.__version__)" \
    | tee "$out/versions.txt"
python3 benchmarks/bench_paper_decode.py --device cuda --tokens 32 --folder /tmp/paper-zeros \
    | tee "$out/paper_decode_cuda.md"
