"""Install numba into Blender's user modules folder, so that Waxwork's solver
runs its compiled kernels there (2-2.5x faster; docs/design.md, "Compiled
kernels"). Blender's bundled Python has numpy but not numba.

    blender -b -P scripts/install_numba.py

Runs Blender's own Python (``sys.executable``) with pip, so the wheels match
its version and platform; ``--no-deps`` keeps Blender's numpy. Restart
Blender afterwards. To undo, delete the ``numba*`` and ``llvmlite*``
folders of the folder it prints.
"""

import subprocess
import sys

import bpy

# numba 0.68 accepts numpy 1.22 to 2.5 and Python 3.10 and later (Blender 4.2 to 5.x).
PACKAGES = ("numba==0.68.1", "llvmlite==0.50.0")


def main():
    target = bpy.utils.user_resource("SCRIPTS", path="modules", create=True)
    python = sys.executable
    if subprocess.run([python, "-m", "pip", "--version"], capture_output=True).returncode != 0:
        subprocess.run([python, "-m", "ensurepip", "--user"], check=True)
    cmd = [python, "-m", "pip", "install", "--no-deps", "--upgrade", "--target", target, *PACKAGES]
    print("install_numba:", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)
    print(f"install_numba: numba is in {target}; restart Blender (the panel's Last Solve box then says compiled)")


if __name__ == "__main__":
    main()
