#!/usr/bin/env bash
# The test command: lint, format check, then the whole test suite.
# Extra arguments go to pytest (e.g. scripts/check.sh -k form_factor).
set -euo pipefail
cd "$(dirname "$0")/.."
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/python -m pytest "$@"
