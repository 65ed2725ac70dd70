"""`rigfit client blender --out DIR`: the Blender add-on (clients/blender/rigfit_blender) as an installable zip.

`build_blender_zip(out_dir)` -> the zip's path, `DIR/rigfit-blender-<version>.zip` (version from the
add-on's blender_manifest.toml). The manifest and the package's .py files sit at the zip's root, the layout
`blender --command extension install-file` and Edit > Preferences > Get Extensions > Install from Disk take.
The sources are read from the rigfit checkout this package is installed from (scripts/install.sh installs
it editable); elsewhere a one-line RigfitError says so.
"""

from __future__ import annotations

import tomllib
import zipfile
from pathlib import Path

from rigfit_proto.errors import RigfitError

SOURCES = Path(__file__).resolve().parents[3] / "clients" / "blender" / "rigfit_blender"
MANIFEST = "blender_manifest.toml"


def addon_files(src: Path = SOURCES) -> list[Path]:
    """The files that go into the zip: the manifest and every .py of the package, sorted."""
    if not (src / MANIFEST).is_file():
        raise RigfitError("the Blender add-on's sources (clients/blender/rigfit_blender) are not beside this "
                          "installation: run `rigfit client blender` from a rigfit source checkout")
    return [src / MANIFEST, *sorted(p for p in src.glob("*.py") if p.is_file())]


def build_blender_zip(out_dir: str | Path, src: Path = SOURCES) -> Path:
    files = addon_files(src)
    try:
        manifest = tomllib.loads(files[0].read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise RigfitError(f"{MANIFEST} of the add-on does not parse: {e}") from None
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise RigfitError(f"--out {out_dir.name}: exists and is not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / f"rigfit-blender-{manifest['version']}.zip"
    tmp = out.with_suffix(".zip.part")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
        for f in files:
            z.write(f, f.name)
    tmp.replace(out)
    return out
