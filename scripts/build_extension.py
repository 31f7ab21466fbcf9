"""Build the installable extension zip ``dist/waxwork-<version>.zip``.

Blender's extension builder wants ``__init__.py`` beside
``blender_manifest.toml``; the repository keeps the manifest at its root and
the package in ``addon/``, so both are staged into a temporary folder first.
The builder is the bpy module's own (``bl_pkg``), so no Blender binary is
needed; the zip is validated after it is built.

    python scripts/build_extension.py [--output-dir dist]
"""

import argparse
import shutil
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _extension_cli(args):
    import bpy  # noqa: F401  (puts Blender's bundled add-ons on sys.path)
    from bl_pkg.bl_extension_cli import cli_extension_handler

    return cli_extension_handler(args)


def build(output_dir):
    """Stage, build and validate; returns the zip's path."""
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    output_dir = Path(output_dir).resolve()
    output_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        stage = Path(tmp) / manifest["id"]
        shutil.copytree(ROOT / "addon", stage, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        shutil.copy2(ROOT / "blender_manifest.toml", stage / "blender_manifest.toml")
        if _extension_cli(["build", "--source-dir", str(stage), "--output-dir", str(output_dir)]) != 0:
            raise SystemExit("build_extension: the extension build failed")
    zip_path = output_dir / f"{manifest['id']}-{manifest['version']}.zip"
    if not zip_path.is_file():
        raise SystemExit(f"build_extension: expected {zip_path} after the build")
    if _extension_cli(["validate", str(zip_path)]) != 0:
        raise SystemExit(f"build_extension: {zip_path} does not validate")
    return zip_path


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--output-dir", default=str(ROOT / "dist"))
    args = parser.parse_args(argv)
    print(build(args.output_dir))


if __name__ == "__main__":
    sys.exit(main())
