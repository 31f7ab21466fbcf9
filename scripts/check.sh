#!/usr/bin/env bash
# The test command: lint, format check, the whole test suite (with the solver's
# compiled kernels), and the whole suite again on bpy 4.2 when setup_env.sh made
# .venv-bpy42 (it says so if not), which has no numba: there the solver runs its
# numpy code. Without .venv-bpy42, the solver tests run again with numba off.
# Extra arguments go to pytest (e.g. scripts/check.sh -k form_factor).
set -euo pipefail
cd "$(dirname "$0")/.."
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/python -m pytest "$@"
[ $# -eq 0 ] || exit 0
if [ -x .venv-bpy42/bin/python ]; then
    echo "check: the whole suite on bpy 4.2, numpy only"
    .venv-bpy42/bin/python -m pytest -q tests
else
    echo "check: the solver tests, numpy only"
    WAXWORK_NUMPY_ONLY=1 .venv/bin/python -m pytest -q tests/solver
fi
