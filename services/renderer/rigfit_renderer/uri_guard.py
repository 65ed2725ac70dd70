"""External references in glTF-family rig files, checked before Blender sees the file. Pure Python (no bpy).

A glTF (`.gltf` JSON, or the JSON chunk of a `.glb` / `.vrm`) names its buffers and images by URI. Blender's
importer follows any URI it is given: `../../../../etc/passwd` is read (and then crashes the process), an
absolute path or `file:` URI reads the machine's files. `check_gltf_refs(path)` refuses every `uri` in the
document that is not a `data:` URI or a plain relative path that stays inside the rig's folder: absolute paths
(POSIX or drive letters), `..` segments (also percent-encoded), any scheme (`file:`, `http:`, ...), a NUL byte,
or a relative path whose target (symlinks resolved) lies outside the folder. Every refusal is a
RigImportError with one line naming the URI; the document itself must parse (else one line saying so).
"""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path
from urllib.parse import unquote

from .errors import RigImportError

GLTF_SUFFIXES = (".gltf", ".glb", ".vrm")
MAX_JSON_BYTES = 256 << 20    # a JSON chunk larger than this is not a rig we read
MAX_DEPTH = 64                # glTF documents nest a dozen levels; deeper is hostile
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")
_GLB_MAGIC, _JSON_CHUNK = b"glTF", 0x4E4F534A


def _refuse(path: Path, why: str) -> RigImportError:
    return RigImportError(f"{path.name}: {why}")


def gltf_json(path: Path) -> dict:
    """The glTF JSON document of a .gltf file or of a .glb/.vrm (its first chunk). RigImportError if unreadable."""
    with open(path, "rb") as f:
        head = f.read(20)
        if head[:4] == _GLB_MAGIC:
            if len(head) < 20:
                raise _refuse(path, "the glTF binary header is cut short (damaged file)")
            _magic, _version, total, length, kind = struct.unpack("<4sIIII", head)
            if kind != _JSON_CHUNK or length > min(total, MAX_JSON_BYTES):
                raise _refuse(path, "the glTF binary has no readable JSON chunk (damaged file)")
            raw = f.read(length)
            if len(raw) < length:
                raise _refuse(path, "the glTF binary's JSON chunk is cut short (damaged file)")
        else:
            raw = head + f.read(MAX_JSON_BYTES)
    try:
        doc = json.loads(raw.decode("utf-8-sig"))
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        why = "nested too deeply" if isinstance(e, RecursionError) else str(e).splitlines()[0][:120]
        raise _refuse(path, f"the glTF JSON cannot be read ({why})") from None
    if not isinstance(doc, dict):
        raise _refuse(path, "the glTF JSON is not an object")
    return doc


def _uris(doc: dict, path: Path):
    """(where, uri) for every string under a "uri" key, walked without recursion (depth-limited)."""
    stack: list[tuple[object, str, int]] = [(doc, "", 0)]
    while stack:
        node, where, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise _refuse(path, f"the glTF JSON nests deeper than {MAX_DEPTH} levels")
        if isinstance(node, dict):
            for key, value in node.items():
                here = f"{where}.{key}" if where else str(key)
                if key == "uri" and isinstance(value, str):
                    yield here, value
                elif isinstance(value, (dict, list)):
                    stack.append((value, here, depth + 1))
        elif isinstance(node, list):
            stack.extend((v, f"{where}[{i}]", depth + 1) for i, v in enumerate(node) if isinstance(v, (dict, list)))


def uri_problem(uri: str, folder: Path) -> str | None:
    """Why `uri` may not be followed from a rig in `folder` (None: a data: URI or a path inside the folder)."""
    if uri[:5].lower() == "data:":
        return None
    text = unquote(uri)
    if "\x00" in text:
        return "holds a NUL byte"
    if _SCHEME.match(text):
        return "is a URL or drive path (only data: URIs and files beside the rig are read)"
    if text.startswith(("/", "\\")):
        return "is an absolute path"
    if ".." in re.split(r"[\\/]", text):
        return "climbs out of the rig's folder (..)"
    root = folder.resolve()
    target = (root / text).resolve()
    if target != root and root not in target.parents:
        return "points outside the rig's folder (a symbolic link?)"
    return None


def check_gltf_refs(path: str | Path) -> None:
    """Refuse a glTF-family file whose buffers or images reference anything outside its folder (module doc)."""
    path = Path(path)
    if path.suffix.lower() not in GLTF_SUFFIXES:
        return
    doc = gltf_json(path)
    for where, uri in _uris(doc, path):
        why = uri_problem(uri, path.parent)
        if why:
            shown = uri if len(uri) <= 80 else uri[:77] + "..."
            raise _refuse(path, f"{where} {shown!r} {why}: refused; embed it (.glb or a data: URI) or put the "
                                "file beside the rig (a .zip of the folder)")
