"""Regenerate ``schemas/usdRelight/{generatedSchema.usda,plugInfo.json}`` from ``schema.usda``.

Runs usdGenSchema (shipped in the usd-core wheel; needs jinja2) on the source schema, then makes
plugInfo.json relocatable: the ``@PLUG_INFO_*@`` placeholders that a CMake build would fill in are
replaced by paths relative to the plugInfo.json itself, so the folder works wherever it lies.

    python -m usdrelight.usd.genschema [--check]

``--check`` regenerates into a temporary folder and exits 1 if the committed files differ.
"""

from __future__ import annotations

import argparse
import filecmp
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from usdrelight.usd.plugin import SCHEMA_DIR

GENERATED = ("generatedSchema.usda", "plugInfo.json")

_PLACEHOLDERS = {
    '"@PLUG_INFO_LIBRARY_PATH@"': '""',
    '"@PLUG_INFO_RESOURCE_PATH@"': '"."',
    '"@PLUG_INFO_ROOT@"': '"."',
}


def generate(out_dir: Path, schema_dir: Path = SCHEMA_DIR) -> None:
    """Write the generated files for ``schema_dir/schema.usda`` into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    subprocess.run(
        [sys.executable, "-m", "pxr.Usd.usdGenSchema", "-q", str(schema_dir / "schema.usda"), str(out_dir)],
        check=True,
        cwd=schema_dir,
        capture_output=True,  # usdGenSchema warns about C++ build files a codeless schema lacks
    )
    plug_info = out_dir / "plugInfo.json"
    text = plug_info.read_text()
    for placeholder, value in _PLACEHOLDERS.items():
        text = text.replace(placeholder, value)
    plug_info.write_text(text)


def stale_files(schema_dir: Path = SCHEMA_DIR) -> list[str]:
    """Names of generated files that differ from what ``schema.usda`` generates now."""
    with tempfile.TemporaryDirectory() as tmp:
        generate(Path(tmp), schema_dir)
        return [
            name
            for name in GENERATED
            if not (schema_dir / name).exists() or not filecmp.cmp(Path(tmp) / name, schema_dir / name, shallow=False)
        ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="fail if the committed files are stale")
    args = parser.parse_args(argv)
    if args.check:
        stale = stale_files()
        if stale:
            print(f"stale generated schema files in {SCHEMA_DIR}: {', '.join(stale)}; "
                  "run: python -m usdrelight.usd.genschema", file=sys.stderr)
            return 1
        print("generated schema files are up to date")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        generate(Path(tmp))
        for name in GENERATED:
            shutil.copyfile(Path(tmp) / name, SCHEMA_DIR / name)
    print(f"wrote {', '.join(GENERATED)} in {SCHEMA_DIR}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
