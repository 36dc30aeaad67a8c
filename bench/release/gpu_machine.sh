#!/usr/bin/env bash
# The one-command GPU check (`make gpu-check`): on a machine with an NVIDIA GPU, a CUDA build of torch and no
# registry. No virtual environment: it uses the machine's python (PYTHON=..., default python3).
#
#   1. refuses without CUDA: exit 2, one line, nothing installed or written;
#   2. installs what the project needs and the machine lacks (trimesh, safetensors, pytest and its
#      dependencies, setuptools >= 68, wheel) from gpu-wheels/ (prepared elsewhere by `make gpu-wheels`,
#      carried with the working tree), never torch or numpy, without any index;
#   3. installs this checkout without dependencies (pip install --no-deps --no-build-isolation -e .);
#   4. runs python -m bench.release.gpu --require-cuda (every part capped, 480 s in all; the whole script
#      stopped at 540 s), which writes runs/gpu-check/gpu-check.{json,md} and prints the table. Exit status:
#      bench/release/gpu.py's (0 when no part failed), 2 when it cannot start.
set -uo pipefail
cd "$(dirname "$0")/../.."
PY=${PYTHON:-python3}
WHEELS=${GPU_WHEELS:-gpu-wheels}

if ! "$PY" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' >/dev/null 2>&1; then
    what=$("$PY" -c 'import torch; print(f"torch {torch.__version__} (cuda {torch.version.cuda})")' 2>/dev/null \
           || echo "$PY without torch")
    echo "gpu check: no CUDA device visible to $what; run it on a machine with an NVIDIA GPU and a CUDA build of torch" >&2
    exit 2
fi

export PIP_NO_INDEX=1 PIP_FIND_LINKS="$PWD/$WHEELS" PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_BREAK_SYSTEM_PACKAGES=1 \
       PIP_NO_WARN_SCRIPT_LOCATION=1 PIP_ROOT_USER_ACTION=ignore
missing=()
for pair in trimesh:trimesh safetensors:safetensors iniconfig:iniconfig pluggy:pluggy packaging:packaging \
            pygments:pygments pytest:pytest wheel:wheel; do
    "$PY" -c "import ${pair%%:*}" >/dev/null 2>&1 || missing+=("${pair##*:}")
done
"$PY" -c 'import setuptools, sys; sys.exit(int(setuptools.__version__.split(".")[0]) < 68)' >/dev/null 2>&1 \
    || missing+=("setuptools>=68")
if [ ${#missing[@]} -gt 0 ]; then
    if [ ! -d "$WHEELS" ]; then
        echo "gpu check: this machine lacks ${missing[*]} and there is no $WHEELS/ folder; run 'make gpu-wheels' where the registry is reachable and carry $WHEELS/ along" >&2
        exit 2
    fi
    echo "gpu check: installing ${missing[*]} from $WHEELS/"
    "$PY" -m pip install --quiet --no-deps "${missing[@]}" || { echo "gpu check: installing ${missing[*]} failed" >&2; exit 2; }
fi
"$PY" -m pip install --quiet --no-deps --no-build-isolation -e . \
    || { echo "gpu check: pip install --no-deps -e . failed" >&2; exit 2; }

timeout 540 "$PY" -m bench.release.gpu --require-cuda --device cuda --budget 480 --out runs/gpu-check "$@"
rc=$?
[ "$rc" -eq 124 ] && echo "gpu check: stopped after 540 s (the parts' caps should have ended it sooner)" >&2
exit "$rc"
