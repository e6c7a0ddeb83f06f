#!/usr/bin/env bash
# Issue 21's GPU figures, prepared for a session that is lent a GPU machine (the device tool): run from the
# repository root there, where python3 holds a CUDA PyTorch and transformers, with this package from src/:
#
#     bash benchmarks/gpu_check.sh            # the tables go to $OUT when it is set, else to ./gpu-check/
#
# 1. the paper-size decode (bench_paper_decode.py --device cuda: 7.9 B parameters, bf16, batch 1, against the GPU's
#    copy bandwidth); 2. the control loop (bench_control.py --device cuda: the demo preset and the paper's encoders,
#    fp32 and bf16); 3. the policy's CUDA test (acts as on the CPU, behaviour cloning fits). Each part runs even
#    when one before it failed (its log says why); the script's status is the first failure's.
# The image's transformers is older than this project's range: carry .gpu-wheels (benchmarks/gpu_wheels.sh, run
# here first); benchmarks/gpu_site.py installs from it, into a folder of its own ahead of the image's packages,
# the wheels whose requirement the image does not meet (a missing one stops the script here, by name).
# Not yet run on a GPU: this project's sessions have not been lent one since it was written.
set -uo pipefail
out=${OUT:-gpu-check}
mkdir -p "$out"
export PYTHONPATH=src PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1
if [ -f .gpu-wheels/requirements.txt ]; then  # carried: benchmarks/gpu_wheels.sh made it
    site=$(mktemp -d)
    # shellcheck disable=SC2046  # one pin a line
    python3 benchmarks/gpu_site.py .gpu-wheels "$site" $(cat .gpu-wheels/requirements.txt) 2>&1 | tee "$out/site.txt"
    [ "${PIPESTATUS[0]}" -eq 0 ] || exit 1
    export PYTHONPATH="src:$site"
fi
status=0
part() {  # part NAME COMMAND...: runs COMMAND, its output to the screen and to $out/NAME
    local name=$1
    shift
    "$@" 2>&1 | tee "$out/$name"
    local rc=${PIPESTATUS[0]}
    if [ "$rc" -ne 0 ]; then
        echo "gpu_check: $name failed with status $rc" | tee -a "$out/$name"
        [ "$status" -eq 0 ] && status=$rc
    fi
}
part gpu.csv nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
part versions.txt python3 -c "import torch, transformers; print('torch', torch.__version__, 'transformers', transformers.__version__)"
part paper_decode_cuda.md python3 benchmarks/bench_paper_decode.py --device cuda --tokens 32 --folder /tmp/paper-zeros
part control_cuda.md python3 benchmarks/bench_control.py --presets demo,paper --device cuda
part policy_cuda_test.txt python3 -m pytest -q -p no:cacheprovider tests/test_control_policy.py -k gpu
exit "$status"
