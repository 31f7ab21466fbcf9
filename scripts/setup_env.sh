#!/usr/bin/env bash
# Create (or bring up to date) the development environment in .venv: Python 3.13,
# the pinned packages of requirements-dev.txt, and the system libraries that bpy
# needs to render headless (EGL/Mesa). Idempotent: a second run changes nothing.
#
# Python 3.13 is looked for in this order: $WAXWORK_PYTHON, python3.13 on PATH,
# pyenv's 3.13.* versions. If a Python 3.11 is found the same way
# ($WAXWORK_PYTHON311, python3.11, pyenv 3.11.*), .venv-bpy42 gets bpy 4.2
# (requirements-bpy42.txt), for the Blender tests on the oldest supported Blender.
set -euo pipefail
cd "$(dirname "$0")/.."

fail() { echo "setup_env: FAILED: $*" >&2; exit 1; }

# find_python MINOR [override]: a python3.MINOR, from the override, PATH or pyenv.
find_python() {
    local minor=$1 candidates=()
    [ -n "${2:-}" ] && candidates+=("$2")
    command -v "python3.$minor" >/dev/null 2>&1 && candidates+=("$(command -v "python3.$minor")")
    if command -v pyenv >/dev/null 2>&1; then
        local root; root=$(pyenv root)
        for p in "$root"/versions/3."$minor"*/bin/python3."$minor"; do [ -x "$p" ] && candidates+=("$p"); done
    fi
    for p in "${candidates[@]}"; do
        if "$p" -c "import sys; sys.exit(sys.version_info[:2] != (3, $minor))" 2>/dev/null; then
            echo "$p"; return 0
        fi
    done
    return 1
}

# System libraries bpy loads for headless rendering (Debian package names).
need_libs=(libegl1 libgl1 libgl1-mesa-dri libegl-mesa0 libxi6 libxkbcommon0 libsm6 libxrender1 libxxf86vm1 libxfixes3)
missing=()
if command -v dpkg-query >/dev/null 2>&1; then
    for pkg in "${need_libs[@]}"; do
        dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
    done
fi
if [ ${#missing[@]} -gt 0 ]; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
        echo "setup_env: installing system libraries: ${missing[*]}"
        apt-get update -qq || fail "apt-get update"
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null \
            || fail "apt-get install ${missing[*]}"
    else
        fail "missing system libraries ${missing[*]}: install them (as root: apt-get install ${missing[*]})"
    fi
fi

PY=$(find_python 13 "${WAXWORK_PYTHON:-}") || fail "Python 3.13 not found (bpy 5.3 needs it): install it, or set WAXWORK_PYTHON=/path/to/python3.13"

# make_venv DIR PYTHON MINOR REQUIREMENTS: DIR as a venv of python3.MINOR
# (made again if it is another Python), with REQUIREMENTS installed, and
# checked to import everything the tests use.
make_venv() {
    local dir=$1 py=$2 minor=$3 req=$4
    if [ ! -x "$dir/bin/python" ] || ! "$dir/bin/python" -c "import sys; sys.exit(sys.version_info[:2] != (3, $minor))" 2>/dev/null; then
        rm -rf "$dir"
        "$py" -m venv "$dir" || fail "could not create $dir with $py"
    fi
    "$dir/bin/python" -m pip install --quiet --upgrade pip >/dev/null || fail "pip upgrade ($dir)"
    "$dir/bin/python" -m pip install --quiet -r "$req" || fail "pip install -r $req"
    "$dir/bin/python" -c "import bpy, numpy, OpenEXR, pytest; print('setup_env: ok: $dir with bpy', bpy.app.version_string, 'numpy', numpy.__version__)" \
        || fail "$dir does not import bpy, numpy, OpenEXR and pytest"
}

make_venv .venv "$PY" 13 requirements-dev.txt
if PY311=$(find_python 11 "${WAXWORK_PYTHON311:-}"); then
    make_venv .venv-bpy42 "$PY311" 11 requirements-bpy42.txt
else
    echo "setup_env: no Python 3.11 found: the Blender tests will not run on bpy 4.2 (set WAXWORK_PYTHON311)"
fi
