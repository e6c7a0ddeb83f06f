#!/usr/bin/env bash
# The wheels that benchmarks/gpu_check.sh needs beside the device image's packages: that image's transformers
# (5.17 when last read) and huggingface_hub (1.33) are older than this project's ranges (pyproject.toml), and
# nothing can be fetched there. Run here, where the package registries answer, then carry the folder:
#
#     bash benchmarks/gpu_wheels.sh           # -> .gpu-wheels/ (git-ignored): the venv's own versions, no deps
#     device run, carry [".gpu-wheels"], command "bash benchmarks/gpu_check.sh"
set -euo pipefail
python=${PYTHON:-.venv/bin/python}
mkdir -p .gpu-wheels
for package in transformers huggingface_hub; do
    version=$("$python" -c "from importlib.metadata import version; print(version('$package'))")
    "$python" -m pip download --quiet --no-deps --only-binary=:all: --dest .gpu-wheels "$package==$version"
done
ls -l .gpu-wheels
