"""/api/v1/rigs through FastAPI's TestClient: upload (a real `rigfit register` subprocess), dedupe, paging,
images, isolation between keys, delete. The sample rig is registered once for the module; the bundled kaiju rig
(rigs/kaiju) once."""

from __future__ import annotations

import hashlib
import json
import shutil

import pytest
from fastapi.testclient import TestClient

from conftest import RIG_FILES
from rigfit_api.main import create_app
from api_helpers import assert_error
from rigfit_api.settings import Settings

KAIJU = RIG_FILES["kaiju"]
API = "/api/v1"




def upload(client, key, path, name=None, **fields):
    with open(path, "rb") as f:
        return client.post(f"{API}/rigs", headers={"X-API-Key": key}, files={"file": (name or path.name, f)},
                           data=fields)


@pytest.fixture(scope="module")
def env(tmp_path_factory, sample_rig_blend):
    data = tmp_path_factory.mktemp("api-rigs")
    app = create_app(Settings(data=data, database=None, broker=None, max_upload_mb=64, register_timeout_s=300))
    client = TestClient(app)
    store = app.state.store
    keys = {name: store.create_key(name) for name in ("alice", "bob")}
    resp = upload(client, keys["alice"], sample_rig_blend)
    assert resp.status_code == 201, resp.text
    return {"app": app, "client": client, "store": store, "keys": keys, "data": data, "rig": resp.json(),
            "blend": sample_rig_blend}


def H(env, who="alice") -> dict:
    return {"X-API-Key": env["keys"][who]}


def rig_dirs(env) -> set[str]:
    return {p.name for p in (env["data"] / "rigs").iterdir()}


def test_upload_registers_the_rig(env):
    rig = env["rig"]
    assert set(rig) >= {"id", "registration", "sha256", "filename", "created_at", "options"}
    assert rig["sha256"] == hashlib.sha256(env["blend"].read_bytes()).hexdigest()
    assert rig["filename"] == "sample_rig.blend"
    reg = rig["registration"]
    assert reg["format"] == "rigfit.registration/1" and reg["rig"]["armature"] == "Armature"
    assert {c["name"] for c in reg["facial_controls"]} >= {"jaw", "lip.T"}
    folder = env["data"] / "rigs" / rig["id"]
    assert (folder / "upload" / "sample_rig.blend").read_bytes() == env["blend"].read_bytes()
    assert json.loads((folder / "reg" / "registration.json").read_text()) == reg
    assert (folder / "reg" / "neutral.png").is_file() and (folder / "reg" / "scene.blend").is_file()
    assert list((env["data"] / "tmp").iterdir()) == []


def test_a_zip_holding_the_rig_registers_it(env, tmp_path):
    import zipfile

    bundle = tmp_path / "character.zip"
    with zipfile.ZipFile(bundle, "w") as z:
        z.write(env["blend"], "character/sample_rig.blend")
        z.writestr("character/textures/readme.txt", "textures travel beside the rig")
    resp = upload(env["client"], env["keys"]["bob"], bundle)
    assert resp.status_code == 201, resp.text
    rig = resp.json()
    assert rig["filename"] == "character.zip"
    assert {c["name"] for c in rig["registration"]["facial_controls"]} == \
        {c["name"] for c in env["rig"]["registration"]["facial_controls"]}
    assert env["client"].delete(f"{API}/rigs/{rig['id']}", headers={"X-API-Key": env["keys"]["bob"]}).status_code == 204


def test_same_file_again_is_the_same_rig(env):
    before = rig_dirs(env)
    resp = upload(env["client"], env["keys"]["alice"], env["blend"], name="renamed.blend", armature="Other")
    assert resp.status_code == 200, resp.text
    assert resp.json() == env["rig"]
    assert rig_dirs(env) == before
    assert list((env["data"] / "tmp").iterdir()) == []


def test_get_rig(env):
    resp = env["client"].get(f"{API}/rigs/{env['rig']['id']}", headers=H(env))
    assert resp.status_code == 200 and resp.json() == env["rig"]


def test_another_keys_rig_is_404_like_a_missing_one(env):
    rid = env["rig"]["id"]
    c = env["client"]
    for suffix in ("", "/neutral.png", "/impact/jaw.png"):
        other = c.get(f"{API}/rigs/{rid}{suffix}", headers=H(env, "bob"))
        missing = c.get(f"{API}/rigs/{'0' * 32}{suffix}", headers=H(env, "bob"))
        assert_error(other, 404, "rig_not_found")
        assert other.json()["error"]["message"].replace(rid, "ID") == missing.json()["error"]["message"].replace("0" * 32, "ID")
    assert_error(c.delete(f"{API}/rigs/{rid}", headers=H(env, "bob")), 404, "rig_not_found")
    assert c.get(f"{API}/rigs", headers=H(env, "bob")).json()["total"] == 0
    assert (env["data"] / "rigs" / rid).is_dir()


def test_neutral_png(env):
    rid = env["rig"]["id"]
    resp = env["client"].get(f"{API}/rigs/{rid}/neutral.png", headers=H(env))
    assert resp.status_code == 200 and resp.headers["content-type"] == "image/png"
    assert resp.content == (env["data"] / "rigs" / rid / "reg" / "neutral.png").read_bytes()


def test_impact_maps_of_every_control(env):
    rid = env["rig"]["id"]
    reg_dir = env["data"] / "rigs" / rid / "reg"
    for control in env["rig"]["registration"]["facial_controls"]:
        resp = env["client"].get(f"{API}/rigs/{rid}/impact/{control['name']}.png", headers=H(env))
        assert resp.status_code == 200, (control["name"], resp.text)
        assert resp.content == (reg_dir / control["impact_map"]).read_bytes()
    for bone in ("nope", "..%2Fneutral", "..%2F..%2Freg%2Fneutral", "%2E%2E%2Fregistration", "jaw.png%00"):
        resp = env["client"].get(f"{API}/rigs/{rid}/impact/{bone}.png", headers=H(env))
        assert resp.status_code == 404, (bone, resp.text)
        assert resp.headers["content-type"].startswith("application/json")


def test_impact_map_of_a_bone_with_odd_characters(env):
    """Bone names may hold any character: the name is matched against registration.json, never joined to a
    path; an impact_map that points outside the registration folder is not served."""
    store, data = env["store"], env["data"]
    owner = store.authenticate(env["keys"]["alice"])
    src = data / "rigs" / env["rig"]["id"] / "reg"
    rid = "odd" + "0" * 29
    reg_dir = data / "rigs" / rid / "reg"
    shutil.copytree(src, reg_dir)
    reg = json.loads((src / "registration.json").read_text())
    odd = "Mund/ober? #1 ü%"
    reg["facial_controls"][0]["name"] = odd
    reg["facial_controls"][1]["name"] = "escape"
    reg["facial_controls"][1]["impact_map"] = "../upload/secret.png"
    (data / "rigs" / rid / "upload").mkdir()
    (data / "rigs" / rid / "upload" / "secret.png").write_bytes(b"\x89PNG secret")
    store.add_rig(owner, rid, "f" * 64, "odd.blend", {}, reg)
    try:
        from urllib.parse import quote

        resp = env["client"].get(f"{API}/rigs/{rid}/impact/{quote(odd, safe='')}.png", headers=H(env))
        assert resp.status_code == 200, resp.text
        assert resp.content == (reg_dir / reg["facial_controls"][0]["impact_map"]).read_bytes()
        assert_error(env["client"].get(f"{API}/rigs/{rid}/impact/escape.png", headers=H(env)), 404, "image_not_found")
    finally:
        assert env["client"].delete(f"{API}/rigs/{rid}", headers=H(env)).status_code == 204
    assert not (data / "rigs" / rid).exists()


def test_registration_error_is_a_422_with_its_message(env):
    before = rig_dirs(env)
    bad = env["data"] / "garbage.blend"
    bad.write_bytes(b"this is not a blend file" * 100)
    msg = assert_error(upload(env["client"], env["keys"]["alice"], bad), 422, "rig_invalid")
    assert not msg.startswith("rigfit: error:") and "\n" not in msg
    assert rig_dirs(env) == before
    assert list((env["data"] / "tmp").iterdir()) == []


def test_registration_options_are_passed_to_register(env):
    """bob has no rig of these bytes, so this registers (and fails on the armature name)."""
    before = rig_dirs(env)
    resp = upload(env["client"], env["keys"]["bob"], env["blend"], armature="NoSuchArmature")
    assert_error(resp, 422, "rig_invalid", "NoSuchArmature")
    assert rig_dirs(env) == before
    assert_error(upload(env["client"], env["keys"]["bob"], env["blend"], include="(unclosed"), 422,
                 "invalid_request", "include")
    assert_error(upload(env["client"], env["keys"]["bob"], env["blend"], tweakers="maybe"), 422,
                 "invalid_request", "tweakers")
    empty = env["data"] / "empty.glb"
    empty.write_bytes(b"")
    assert_error(upload(env["client"], env["keys"]["bob"], empty), 422, "rig_invalid", "empty")


def test_real_rig_and_paging(env):
    c = env["client"]
    resp = upload(c, env["keys"]["alice"], KAIJU, head_bone="Head")
    assert resp.status_code == 201, resp.text
    kaiju = resp.json()
    assert kaiju["options"] == {"head_bone": "Head"}
    assert kaiju["registration"]["head_bone"] == "Head"
    assert "Chin" in {ctl["name"] for ctl in kaiju["registration"]["facial_controls"]}
    assert c.get(f"{API}/rigs/{kaiju['id']}/impact/Chin.png", headers=H(env)).status_code == 200
    page = c.get(f"{API}/rigs?limit=1", headers=H(env)).json()
    assert (page["total"], page["offset"], page["limit"]) == (2, 0, 1)
    assert [r["id"] for r in page["items"]] == [kaiju["id"]]  # newest first
    page2 = c.get(f"{API}/rigs?limit=1&offset=1", headers=H(env)).json()
    assert [r["id"] for r in page2["items"]] == [env["rig"]["id"]]
    assert c.get(f"{API}/rigs?offset=5", headers=H(env)).json()["items"] == []
    assert len(c.get(f"{API}/rigs?limit=100", headers=H(env)).json()["items"]) == 2
    assert_error(c.get(f"{API}/rigs?limit=101", headers=H(env)), 422, "invalid_request", "limit")
    # delete it: files and row go; uploading it again registers anew
    assert c.delete(f"{API}/rigs/{kaiju['id']}", headers=H(env)).status_code == 204
    assert not (env["data"] / "rigs" / kaiju["id"]).exists()
    assert_error(c.get(f"{API}/rigs/{kaiju['id']}", headers=H(env)), 404, "rig_not_found")
    assert_error(c.delete(f"{API}/rigs/{kaiju['id']}", headers=H(env)), 404, "rig_not_found")


def test_delete_refused_while_a_job_is_active(env):
    """409 rig_in_use while a job of the rig is queued; after cancelling, the delete goes through."""
    c, store = env["client"], env["store"]
    resp = upload(c, env["keys"]["bob"], env["blend"])
    assert resp.status_code == 201, resp.text
    rid = resp.json()["id"]
    neutral = (env["data"] / "rigs" / rid / "reg" / "neutral.png").read_bytes()
    job = c.post(f"{API}/jobs", headers=H(env, "bob"), data={"rig_id": rid},
                 files={"frames": ("neutral.png", neutral, "image/png")})
    assert job.status_code == 202, job.text
    assert_error(c.delete(f"{API}/rigs/{rid}", headers=H(env, "bob")), 409, "rig_in_use", "cancel")
    assert (env["data"] / "rigs" / rid / "reg").is_dir()
    assert c.post(f"{API}/jobs/{job.json()['id']}/cancel", headers=H(env, "bob")).json()["state"] == "cancelled"
    assert c.delete(f"{API}/rigs/{rid}", headers=H(env, "bob")).status_code == 204
    assert not (env["data"] / "rigs" / rid).exists()
    # the ended job stays readable; its JSON animation still names the rig's registration
    anim = c.get(f"{API}/jobs/{job.json()['id']}/animation", headers=H(env, "bob")).json()
    assert anim["rig_sha256"] and anim["frames"] == []
    assert_error(c.get(f"{API}/jobs/{job.json()['id']}/animation?format=fbx", headers=H(env, "bob")), 409,
                 "animation_empty")
    assert store.get_rig(store.authenticate(env["keys"]["bob"]), rid) is None
