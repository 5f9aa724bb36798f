#!/usr/bin/env bash
# Install resform with its test extras (and the optional Ray and TorchRL extras, so that
# their tests run) into ./.venv and run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e '.[dev,ray,torchrl]'
.venv/bin/ruff check src tests benchmarks
exec .venv/bin/python -m pytest "$@"
