"""rigfit_renderer.uri_guard without Blender: which glTF URIs a rig may carry (.gltf, .glb and .vrm JSON)."""

from __future__ import annotations

import json
import struct

import pytest

from rigfit_renderer.errors import RigImportError
from rigfit_renderer.uri_guard import check_gltf_refs, uri_problem

BAD = ["../../../../etc/passwd", "/etc/passwd", "\\\\server\\share\\x.bin", "file:///etc/passwd",
       "http://example.invalid/x.bin", "HTTPS://example.invalid/x.png", "C:/textures/skin.png", "D:\\x.bin",
       "%2e%2e/%2e%2e/etc/passwd", "tex/../../x.png", "a\x00b.bin", "%00.bin"]
GOOD = ["data:application/octet-stream;base64,AAAA", "DATA:image/png;base64,AAAA", "buffer.bin",
        "textures/skin%20tone.png", "./tex/a.png"]


def gltf(uri: str) -> dict:
    return {"asset": {"version": "2.0"}, "buffers": [{"byteLength": 4, "uri": "data:application/octet-stream;base64,AAAAAA=="}],
            "images": [{"uri": uri}]}


def glb(doc: dict) -> bytes:
    body = json.dumps(doc).encode()
    body += b" " * (-len(body) % 4)
    return struct.pack("<4sIIII", b"glTF", 2, 20 + len(body), len(body), 0x4E4F534A) + body


@pytest.mark.parametrize("uri", BAD)
def test_uris_that_leave_the_folder_are_named(uri, tmp_path):
    assert uri_problem(uri, tmp_path)


@pytest.mark.parametrize("uri", GOOD)
def test_data_and_inside_uris_pass(uri, tmp_path):
    assert uri_problem(uri, tmp_path) is None


@pytest.mark.parametrize("suffix", [".gltf", ".glb", ".vrm"])
@pytest.mark.parametrize("uri", ["../../../../etc/passwd", "file:///etc/passwd", "http://example.invalid/a.png"])
def test_every_gltf_kind_is_checked(suffix, uri, tmp_path):
    doc = gltf(uri)
    path = tmp_path / f"rig{suffix}"
    path.write_bytes(json.dumps(doc).encode() if suffix == ".gltf" else glb(doc))
    with pytest.raises(RigImportError) as info:
        check_gltf_refs(path)
    msg = str(info.value)
    assert msg.startswith(f"rig{suffix}: images[0].uri") and "\n" not in msg and str(tmp_path) not in msg


def test_a_symlink_out_of_the_folder_is_refused(tmp_path):
    outside = tmp_path / "outside.bin"
    outside.write_bytes(b"secret")
    rig_dir = tmp_path / "rig"
    rig_dir.mkdir()
    (rig_dir / "buffer.bin").symlink_to(outside)
    path = rig_dir / "rig.gltf"
    path.write_text(json.dumps(gltf("buffer.bin")))
    with pytest.raises(RigImportError, match="outside the rig's folder"):
        check_gltf_refs(path)
    (rig_dir / "buffer.bin").unlink()
    (rig_dir / "buffer.bin").write_bytes(b"ok")  # the same name as a plain file beside the rig is fine
    check_gltf_refs(path)


def test_uris_anywhere_in_the_document_count(tmp_path):
    doc = gltf("data:image/png;base64,AAAA")
    doc["extensions"] = {"VRM": {"meta": {"thumbnail": {"uri": "../../secret.png"}}}}
    path = tmp_path / "rig.vrm"
    path.write_bytes(glb(doc))
    with pytest.raises(RigImportError, match="extensions.VRM.meta.thumbnail.uri"):
        check_gltf_refs(path)


@pytest.mark.parametrize("content", [b"{not json", b"[1, 2]", b"[" * 100_000 + b"]" * 100_000,
                                     struct.pack("<4sIIII", b"glTF", 2, 40, 999, 0x4E4F534A)])
def test_unreadable_json_is_one_line(content, tmp_path):
    path = tmp_path / ("rig.glb" if content.startswith(b"glTF") else "rig.gltf")
    path.write_bytes(content)
    with pytest.raises(RigImportError) as info:
        check_gltf_refs(path)
    assert "\n" not in str(info.value) and str(info.value).startswith(path.name)


def test_other_formats_are_not_read(tmp_path):
    path = tmp_path / "rig.fbx"
    path.write_bytes(b"../../etc/passwd")
    check_gltf_refs(path)
