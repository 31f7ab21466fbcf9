"""The solver is numpy only: it imports with bpy made unimportable."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_solver_imports_without_bpy():
    code = (
        "import sys; sys.modules['bpy'] = None; sys.modules['mathutils'] = None\n"
        "import addon.solver as s\n"
        "assert 'bpy' not in [m for m in sys.modules if sys.modules[m] is not None]\n"
        "print(len(s.__all__))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) > 5


def test_no_solver_module_mentions_bpy():
    for path in (ROOT / "addon" / "solver").glob("*.py"):
        text = path.read_text()
        assert "import bpy" not in text and "from bpy" not in text, f"{path.name} imports bpy"
