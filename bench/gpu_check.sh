#!/usr/bin/env bash
# The GPU check of issue 18 on one ~80 GB GPU: one JSON line (bench/gpu_check.py says what it holds).
# Needs the pinned packages (requirements.lock) in the Python it runs: .venv if there is one.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-$([ -x .venv/bin/python ] && echo .venv/bin/python || echo python3)}
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 PYTHONUNBUFFERED=1
exec timeout 480 "$PYTHON" bench/gpu_check.py --device cuda --preset paper "$@"
