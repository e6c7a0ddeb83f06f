#!/usr/bin/env bash
# The wheels that benchmarks/gpu_check.sh needs beside the device image's packages: that image's transformers
# (5.17 when last read) and huggingface_hub (1.33) are older than this project's ranges (pyproject.toml), the newer
# ones need packages the image lacks (huggingface_hub 2 imports httpx2; transformers 5.27 requires kernels), and
# nothing can be fetched there. Run here, where the package registries answer, then carry the folder:
#
#     bash benchmarks/gpu_wheels.sh           # -> .gpu-wheels/ (git-ignored)
#     device run, carry [".gpu-wheels"], command "bash benchmarks/gpu_check.sh"
#
# It downloads this venv's transformers and huggingface_hub with everything they require, built for the device's
# Python (DEVICE_PYTHON, 3.12 when last read), and writes their pins to .gpu-wheels/requirements.txt; there
# benchmarks/gpu_site.py installs only the wheels whose requirement the image's own packages do not meet. numpy is
# left out: the image's torch needs its own, and it meets transformers' range.
set -euo pipefail
python=${PYTHON:-.venv/bin/python}
device_python=${DEVICE_PYTHON:-3.12}
rm -rf .gpu-wheels
mkdir -p .gpu-wheels
pins=()
for package in transformers huggingface_hub; do
    pins+=("$package==$("$python" -c "from importlib.metadata import version; print(version('$package'))")")
done
platforms=(manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64)
"$python" -m pip download --quiet --only-binary=:all: --dest .gpu-wheels --python-version "$device_python" \
    --implementation cp "${platforms[@]/#/--platform=}" "${pins[@]}"
rm -f .gpu-wheels/numpy-*.whl
printf '%s\n' "${pins[@]}" >.gpu-wheels/requirements.txt
du -sh .gpu-wheels
cat .gpu-wheels/requirements.txt
