#!/usr/bin/env bash
# Prepare the wheels bench/release/gpu_machine.sh installs on a GPU machine that has no registry (`make gpu-wheels`).
#
# The GPU machines come with Python 3.12 and a CUDA torch (2.11 or 2.13) plus timm, torchvision, typer, rich,
# pyyaml, opencv, scipy (so numpy and pillow too), but not trimesh (pdm synth's shapes), maybe not safetensors
# (the trainer's exported weights; timm usually brings it), pytest and its dependencies (the check runs tests),
# or setuptools >= 68 and wheel (the editable install of this project). This downloads exactly those, as
# wheels for CPython 3.12 on x86-64 Linux (pure-Python ones are py3-none-any), into gpu-wheels/ (ignored by
# git; it travels with the working tree to the GPU machine). Versions are those of this checkout's .venv where
# it has them (the versions the test suite passes with). Never torch, numpy or anything CUDA.
#
#   bash bench/release/gpu_wheels.sh            # here, once (needs the registry)
#   bash bench/release/gpu_machine.sh           # there (no registry): installs what is missing from gpu-wheels/, runs the check
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${GPU_WHEELS:-gpu-wheels}
PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python3

pin() {  # NAME -> NAME==VERSION installed here, else NAME
    "$PY" -c 'import importlib.metadata as m, sys
try:
    print(f"{sys.argv[1]}=={m.version(sys.argv[1])}")
except m.PackageNotFoundError:
    print(sys.argv[1])' "$1"
}

packages=()
for name in trimesh safetensors pytest iniconfig pluggy packaging pygments; do
    packages+=("$(pin "$name")")
done
packages+=("setuptools>=68" "wheel")

mkdir -p "$OUT"
"$PY" -m pip download --quiet --dest "$OUT" --no-deps --only-binary=:all: \
    --python-version 3.12 --implementation cp \
    --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux_2_28_x86_64 \
    "${packages[@]}"
echo "gpu wheels: ${#packages[@]} packages in $OUT/ ($(du -sh "$OUT" | cut -f1)); on the GPU machine run: bash bench/release/gpu_machine.sh"
