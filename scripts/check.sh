#!/usr/bin/env bash
# The test command: lint, format check, the whole test suite, and the Blender
# tests again on bpy 4.2 when setup_env.sh made .venv-bpy42 (it says so if not).
# Extra arguments go to pytest (e.g. scripts/check.sh -k form_factor).
set -euo pipefail
cd "$(dirname "$0")/.."
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/python -m pytest "$@"
if [ -x .venv-bpy42/bin/python ] && [ $# -eq 0 ]; then
    echo "check: the Blender tests on bpy 4.2"
    .venv-bpy42/bin/python -m pytest -q tests/blender
fi
