"""Rig bundles: deterministic ids, verified transfer, nothing but the two files accepted."""

import io
import tarfile

import pytest

from rigfit_proto.bundle import BundleError, bundle_id, pack, unpack, verify


def folder(tmp_path, tag="x"):
    d = tmp_path / f"reg-{tag}"
    d.mkdir()
    (d / "registration.json").write_text('{"a": 1}')
    (d / "scene.blend").write_bytes(b"BLENDER" + tag.encode() * 100)
    (d / "neutral.png").write_bytes(b"not part of the bundle")
    return d


def test_pack_is_deterministic_and_round_trips(tmp_path):
    d = folder(tmp_path)
    rid, data = pack(d)
    assert rid == bundle_id(d) and pack(d) == (rid, data)
    out = unpack(data, tmp_path / "cache" / rid, rid)
    assert (out / "scene.blend").read_bytes() == (d / "scene.blend").read_bytes()
    assert not (out / "neutral.png").exists() and bundle_id(out) == rid
    assert bundle_id(folder(tmp_path, "y")) != rid


def test_corrupt_or_foreign_archives_are_refused(tmp_path):
    d = folder(tmp_path)
    rid, data = pack(d)
    flipped = bytearray(data)
    flipped[1536 + 10] ^= 0xFF  # inside scene.blend (the 2nd member: after 2 headers and 1 data block)
    with pytest.raises(BundleError, match="corrupted"):
        verify(bytes(flipped), rid)
    with pytest.raises(BundleError, match="malformed|exactly"):
        verify(data[:300], rid)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for name in ("registration.json", "scene.blend", "../evil.py"):
            info = tarfile.TarInfo(name)
            info.size = 1
            tar.addfile(info, io.BytesIO(b"x"))
    with pytest.raises(BundleError, match="exactly"):
        unpack(buf.getvalue(), tmp_path / "out", rid)
    assert not (tmp_path / "out").exists() and not (tmp_path / "evil.py").exists()
    with pytest.raises(BundleError, match="missing scene.blend"):
        (d / "scene.blend").unlink()
        pack(d)
