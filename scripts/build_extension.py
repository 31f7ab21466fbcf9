"""Build the installable extension zip ``dist/waxwork-<version>.zip``.

Blender's extension builder wants ``__init__.py`` beside
``blender_manifest.toml``; the repository keeps the manifest at its root and
the package in ``addon/``, so both are staged into a temporary folder first.
The builder is the bpy module's own (``bl_pkg``), so no Blender binary is
needed; each zip is validated after it is built.

    python scripts/build_extension.py [--output-dir dist]
    python scripts/build_extension.py --with-numba [--platforms linux-x64 windows-x64 macos-arm64]

The first zip runs everywhere, with the solver's numpy code unless numba is
installed into Blender (``scripts/install_numba.py``). ``--with-numba``
builds one zip per platform instead (``waxwork-<version>-<platform>.zip``),
each carrying the numba and llvmlite wheels for Blender 4.2-4.5 (Python
3.11) and 5.x (Python 3.13; on Windows on ARM only these), which Blender
installs with the extension: the solver's compiled kernels then run with
nothing else to install. Wheels are downloaded from PyPI once (``pip
download``) into ``<output-dir>/wheels``. numba publishes no wheels for
macOS on Intel: there, the first zip.
"""

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
from install_numba import PACKAGES as NUMBA  # noqa: E402  (the pins, one place)

# Blender's platform names: the wheel platform tags pip may pick for each,
# the Pythons (Blender 4.2-4.5: 3.11, 5.x: 3.13) numba has wheels for there,
# and how a downloaded wheel's platform tag begins and ends.
WHEEL_PLATFORMS = {
    "linux-x64": (("manylinux_2_28_x86_64", "manylinux2014_x86_64"), ("3.11", "3.13"), ("manylinux", "x86_64")),
    "windows-x64": (("win_amd64",), ("3.11", "3.13"), ("win", "amd64")),
    "windows-arm64": (("win_arm64",), ("3.13",), ("win", "arm64")),
    "macos-arm64": (("macosx_14_0_arm64",), ("3.11", "3.13"), ("macosx", "arm64")),
}


def _extension_cli(args):
    import bpy  # noqa: F401  (puts Blender's bundled add-ons on sys.path)
    from bl_pkg.bl_extension_cli import cli_extension_handler

    return cli_extension_handler(args)


def numba_wheels(platform, folder):
    """The numba and llvmlite wheels for ``platform`` and each of its
    Pythons, downloaded into ``folder`` unless there already."""
    tags, pythons, _ = WHEEL_PLATFORMS[platform]
    wheels = []
    for version in pythons:
        tag = "cp" + version.replace(".", "")
        if len(_cached(folder, tag, platform)) < len(NUMBA):
            cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--no-deps", "--only-binary=:all:"]
            cmd += [f"--platform={p}" for p in tags]
            cmd += ["--python-version", version, "--implementation", "cp", "--dest", str(folder), *NUMBA]
            if subprocess.run(cmd).returncode != 0:
                raise SystemExit(
                    f"build_extension: could not download {' '.join(NUMBA)} for {platform}, Python {version}"
                )
        wheels += sorted(_cached(folder, tag, platform))
    return wheels


def _cached(folder, tag, platform):
    """The wheels of ``NUMBA``'s pinned versions for Python ``tag`` (cp311)
    and ``platform`` in ``folder``."""
    names = tuple(pin.replace("==", "-") + f"-{tag}-" for pin in NUMBA)
    return [w for w in folder.glob("*.whl") if w.name.startswith(names) and _for_platform(w, platform)]


def _for_platform(wheel, platform):
    """Whether ``wheel``'s platform tag is one of ``platform``'s."""
    begins, ends = WHEEL_PLATFORMS[platform][2]
    tag = wheel.name.removesuffix(".whl").rsplit("-", 1)[1]
    return tag.startswith(begins) and tag.endswith(ends)


def build(output_dir, numba_platforms=(), wheel_cache=None):
    """Stage, build and validate; returns the zips' paths: one for every
    platform, or with ``numba_platforms`` one per platform with numba's
    wheels (kept in ``wheel_cache``, by default ``output_dir / "wheels"``)."""
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    output_dir = Path(output_dir).resolve()
    output_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        stage = Path(tmp) / manifest["id"]
        shutil.copytree(ROOT / "addon", stage, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        text = (ROOT / "blender_manifest.toml").read_text()
        command = ["build", "--source-dir", str(stage), "--output-dir", str(output_dir)]
        if numba_platforms:
            cache = Path(wheel_cache or output_dir / "wheels")
            cache.mkdir(parents=True, exist_ok=True)
            (stage / "wheels").mkdir()
            for platform in numba_platforms:
                for wheel in numba_wheels(platform, cache):
                    shutil.copy2(wheel, stage / "wheels" / wheel.name)
            names = sorted(w.name for w in (stage / "wheels").iterdir())
            text += f"\nplatforms = {json.dumps(list(numba_platforms))}\n"
            text += "wheels = [\n" + "".join(f'  "./wheels/{n}",\n' for n in names) + "]\n"
            command.append("--split-platforms")
        (stage / "blender_manifest.toml").write_text(text)
        if _extension_cli(command) != 0:
            raise SystemExit("build_extension: the extension build failed")
    stem = f"{manifest['id']}-{manifest['version']}"
    names = [f"{stem}-{p.replace('-', '_')}.zip" for p in numba_platforms] or [f"{stem}.zip"]
    zips = [output_dir / name for name in names]
    for zip_path in zips:
        if not zip_path.is_file():
            raise SystemExit(f"build_extension: expected {zip_path} after the build")
        if _extension_cli(["validate", str(zip_path)]) != 0:
            raise SystemExit(f"build_extension: {zip_path} does not validate")
    return zips


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--output-dir", default=str(ROOT / "dist"))
    parser.add_argument("--with-numba", action="store_true", help="one zip per platform, with numba's wheels")
    parser.add_argument("--platforms", nargs="+", choices=sorted(WHEEL_PLATFORMS), default=sorted(WHEEL_PLATFORMS))
    args = parser.parse_args(argv)
    for zip_path in build(args.output_dir, args.platforms if args.with_numba else ()):
        print(zip_path)


if __name__ == "__main__":
    sys.exit(main())
