"""The studio page in a real headless Chromium against a real `rigfit up` (test_up_e2e's stack and helpers):
enter the key, upload kaiju, see its registration and neutral frame, run a 3-frame job to the end through the
page (live events, previews, confidence plot), play the glTF in the 3D view, download every format, cancel a
second job, reopen a past one; no console errors. Screenshots of each step go to var/test-artifacts/page/.
"""

from __future__ import annotations

import base64
import io
import json
import time

import numpy as np
import pytest
from PIL import Image

from browser_helpers import Shots, chrome, severe_console, wait_file, wait_for
from posed_frames import posed_frames
from conftest import RIG_FILES
from test_up_e2e import client, frames, stack  # noqa: F401 - module fixtures reused (one stack here)

pytestmark = pytest.mark.timeout(600)
KAIJU = RIG_FILES["kaiju"]
REGISTER_S = 240
JOB_S = 240
FORMATS = ("json", "fbx", "bvh", "glb", "blend")
MAGIC = {"fbx": b"Kaydara FBX Binary", "bvh": b"HIERARCHY", "glb": b"glTF"}


@pytest.fixture(scope="module")
def downloads(tmp_path_factory):
    return tmp_path_factory.mktemp("downloads")


@pytest.fixture(scope="module")
def browser(downloads):
    driver = chrome(downloads)
    try:
        yield driver
    finally:
        driver.quit()


def _by_id(driver, element_id: str):
    return driver.find_element("id", element_id)


def _frame_files(client, rig_id: str, n: int, folder) -> list[str]:
    paths = []
    for _, (name, png, _mime) in frames(client, {"id": rig_id}, n):
        (folder / name).write_bytes(png)
        paths.append(str(folder / name))
    return paths


def _canvas(driver) -> np.ndarray:
    url = driver.execute_script("return document.querySelector('#viewer canvas').toDataURL('image/png')")
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))).convert("RGB"), float)


def _at_frame(driver, key: str, frame: int) -> np.ndarray:
    """The 3D view after pressing `key` on the frame slider, once it shows scene frame `frame`."""
    _by_id(driver, "scrub").send_keys(key)
    wait_for(driver, f"document.getElementById('scrub-frame').dataset.frame === '{frame}'", 10, f"frame {frame}")
    time.sleep(0.5)  # a few animation frames drawn at the new time
    return _canvas(driver)


def _start_job(driver, paths: list[str], renders: int) -> str:
    old = _by_id(driver, "job-id").text
    _by_id(driver, "frames-file").send_keys("\n".join(paths))
    wait_for(driver, f"document.getElementById('frames-status').textContent.startsWith('{len(paths)} file')", 10)
    renders_box = _by_id(driver, "opt-renders")
    renders_box.clear()
    renders_box.send_keys(str(renders))
    _by_id(driver, "job-start").click()
    return wait_for(driver, f"(t => t && t !== {json.dumps(old)} && t)(document.getElementById('job-id').textContent)",
                    60, "the new job's id")


def _click_when_stable(driver, css: str, tries: int = 5) -> None:
    """Clicks `css`, again if the page re-rendered it between finding and clicking (the jobs list refreshes)."""
    from selenium.common.exceptions import StaleElementReferenceException

    for attempt in range(tries):
        try:
            driver.find_element("css selector", css).click()
            return
        except StaleElementReferenceException:
            if attempt == tries - 1:
                raise


def test_the_page_runs_a_job_end_to_end(stack, client, browser, downloads, tmp_path):  # noqa: F811
    d = browser
    shots = Shots(d)
    root = stack.url.removesuffix("/api/v1")
    d.get(root + "/")
    assert d.title == "rigfit studio"
    shots.take("empty")

    # a wrong key, then a file that is no rig: one line each on the page, no traceback, no server path
    _by_id(d, "key").send_keys("rk_not-a-key")
    _by_id(d, "key-save").click()
    wait_for(d, "document.getElementById('key-state').dataset.ok === 'false'", 30, "the wrong key to be refused")
    assert "unknown or revoked" in _by_id(d, "error").text
    _by_id(d, "key").send_keys(stack.key)
    _by_id(d, "key-save").click()
    wait_for(d, "document.getElementById('key-state').dataset.ok === 'true'", 30, "the key to be accepted")
    notes = tmp_path / "notes.txt"
    notes.write_text("not a rig")
    _by_id(d, "rig-file").send_keys(str(notes))
    wait_for(d, "document.getElementById('error').textContent.includes('notes.txt')", 30, "the refusal")
    error = _by_id(d, "error").text
    assert "unsupported rig file type" in error and "\n" not in error and "Traceback" not in error, error
    assert str(stack.data) not in error and str(tmp_path) not in error, error
    shots.take("refusals")
    logged = severe_console(d)  # the browser logs each refused request; nothing else may be logged
    assert [("status of 401" in e["message"], "status of 415" in e["message"]) for e in logged] == \
        [(True, False), (False, True)], logged

    # the key: kept in this tab's sessionStorage only, never in the URL
    d.refresh()  # a reload keeps the key (same tab)
    wait_for(d, "document.getElementById('key-state').dataset.ok === 'true'", 30, "the key after a reload")
    _by_id(d, "key-forget").click()
    assert d.execute_script("return sessionStorage.getItem('rigfit.apiKey')") is None
    _by_id(d, "key").send_keys(stack.key)
    _by_id(d, "key-save").click()
    wait_for(d, "document.getElementById('key-state').dataset.ok === 'true'", 30, "the key to be accepted")
    assert d.execute_script("return sessionStorage.getItem('rigfit.apiKey')") == stack.key
    assert d.execute_script("return Object.keys(localStorage).length") == 0
    assert stack.key not in d.current_url
    shots.take("key")

    # the rig: registration shown, neutral frame displayed and downloadable
    _by_id(d, "rig-file").send_keys(str(KAIJU))
    wait_for(d, "document.getElementById('neutral').naturalWidth > 0", REGISTER_S, "the rig's neutral frame")
    rigs = client.get("/rigs").json()["items"]
    assert len(rigs) == 1, rigs
    rig = rigs[0]
    reg = rig["registration"]
    assert _by_id(d, "rig-head").text == reg["head_bone"]
    assert _by_id(d, "rig-controls").text.startswith(f"{len(reg['facial_controls'])}: ")
    warnings = [li.text for li in d.find_elements("css selector", "#rig-warnings li")]
    assert warnings == (reg["warnings"] or ["none"])
    _by_id(d, "neutral-link").click()
    neutral = wait_file(downloads, _by_id(d, "neutral-link").get_attribute("download"), 30)
    assert neutral.read_bytes() == client.get(f"/rigs/{rig['id']}/neutral.png").content
    shots.take("rig")

    # a 3-frame job, followed live
    paths = posed_frames(stack, rig, tmp_path)
    _by_id(d, "opt-smoothing").clear()
    _by_id(d, "opt-smoothing").send_keys("0.3")
    job_id = _start_job(d, paths, renders=40)
    job = client.get(f"/jobs/{job_id}").json()
    assert job["options"]["smoothing"] == 0.3 and job["options"]["budget"] == {"renders": 40}, job
    assert job["options"]["head_motion"] is True and job["frames_total"] == 3, job
    wait_for(d, "document.getElementById('preview').naturalWidth > 0", JOB_S, "the first preview")
    shots.take("running")
    wait_for(d, "document.getElementById('job-state').dataset.state === 'completed'", JOB_S, "the job to complete")
    assert d.execute_script("return document.getElementById('plot').dataset.points") == "3"
    assert d.execute_script("return document.getElementById('preview').naturalWidth") > 0, "the preview went blank"
    wait_for(d, f"(r => r && r.children[1].textContent === 'completed' && r.children[2].textContent === '3/3')"
                f"(document.querySelector(\"#jobs tr[data-job='{job_id}']\"))", 20, "the job's row: completed 3/3")
    assert d.execute_script("return document.getElementById('job-progress').value") == 3
    served = client.get(f"/jobs/{job_id}/animation").json()
    assert f"confidence {served['frames'][-1]['confidence']:.2f}" in _by_id(d, "preview-caption").text

    # the 3D view: the GLB export loaded and its clip playing
    wait_for(d, "Number(document.getElementById('viewer').dataset.clips) >= 1", 120, "the glTF in the 3D view")
    t0 = float(wait_for(d, "Number(document.getElementById('viewer').dataset.time) > 0 && "
                           "document.getElementById('viewer').dataset.time", 20, "the animation to play"))
    wait_for(d, f"Number(document.getElementById('viewer').dataset.time) != {t0}", 10, "the clip time to move")
    view = _canvas(d)
    background = np.array([0x37, 0x47, 0x4F], float)
    covered = (np.abs(view - background).sum(axis=2) > 30).mean()
    assert 0.05 < covered < 0.98, f"the model covers {covered:.1%} of the 3D view"
    shots.take("completed-3d")
    # the slider pauses and shows a frame: the posed frame 1 differs from frames 0 and 2 (both neutral)
    from selenium.webdriver.common.keys import Keys

    v1 = _at_frame(d, Keys.ARROW_RIGHT, 1)  # the slider starts at 0: a key that changes it fires `input`
    shots.take("frame-1")
    v0 = _at_frame(d, Keys.HOME, 0)
    v2 = _at_frame(d, Keys.END, 2)
    moved, still = np.abs(v1 - v0).mean(), np.abs(v2 - v0).mean()
    (shots.folder / "viewer-frames.json").write_text(json.dumps({"mean_abs_rgb_frame1_vs_0": moved,
                                                                  "mean_abs_rgb_frame2_vs_0": still}))
    assert moved > 4 * still and moved > 0.5, f"frame 1 vs 0: {moved:.2f}, frame 2 vs 0: {still:.2f} (mean |RGB|)"

    # every format downloads, with the bytes the API serves
    for fmt in FORMATS:
        d.find_element("css selector", f"#downloads a[data-format='{fmt}']").click()
        got = wait_file(downloads, f"{job_id}.{fmt}", 120).read_bytes()
        if fmt == "json":
            doc = json.loads(got)
            assert doc["format"] == "rigfit.animation/1" and len(doc["frames"]) == 3
        elif fmt in MAGIC:
            assert got.startswith(MAGIC[fmt]), (fmt, got[:20])
        assert got == client.get(f"/jobs/{job_id}/animation", params={"format": fmt}).content, fmt
    shots.take("downloads")

    # a second, longer job cancelled from the page
    more = _frame_files(client, rig["id"], 6, tmp_path)
    second = _start_job(d, more, renders=300)
    wait_for(d, "!document.getElementById('job-cancel').disabled", 30, "the cancel button")
    _by_id(d, "job-cancel").click()
    wait_for(d, "document.getElementById('job-state').dataset.state === 'cancelled'", 60, "the job to be cancelled")
    assert client.get(f"/jobs/{second}").json()["state"] == "cancelled"
    shots.take("cancelled")

    # past jobs, newest first; the first one reopens with its plot and 3D view
    _by_id(d, "jobs-refresh").click()
    wait_for(d, "document.querySelectorAll('#jobs tr').length === 2", 20, "two past jobs")
    rows = d.execute_script("return [...document.querySelectorAll('#jobs tr')].map((r) => r.dataset.job)")  # one read:
    # the list may be redrawn (the cancelled job's end refreshes it) between finding rows and reading them
    assert rows == [second, job_id]
    wait_for(d, f"document.querySelector(\"#jobs tr[data-job='{second}']\").children[1].textContent === 'cancelled'",
             20, "the list to show the cancel")
    _click_when_stable(d, f"#jobs tr[data-job='{job_id}'] button")
    wait_for(d, f"document.getElementById('job-id').textContent === '{job_id}' && "
                "document.getElementById('job-state').dataset.state === 'completed' && "
                "document.getElementById('plot').dataset.points === '3'", 60, "the past job reopened")
    shots.take("past-job")

    assert severe_console(d) == []
    assert stack.key not in stack.err.read_text(errors="replace"), "the key reached the service's log"
