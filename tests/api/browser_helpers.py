"""A real headless Chromium for the page tests (Debian's `chromium` + `chromium-driver`, driven by selenium).

- `chrome(downloads)`: a driver whose downloads land in `downloads`, with the browser console log kept;
  WebGL through SwiftShader (no GPU here). Skips when chromium or its driver is missing, unless
  RIGFIT_REQUIRE_BROWSER=1 (set by .ci/run): then it fails.
- `Shots`: numbered screenshots under var/test-artifacts/page/.
- `wait_for(driver, js, timeout_s)`: polls a JavaScript expression until it is truthy; returns its value.
- `severe_console(driver)`: the console entries at level SEVERE (errors) since the last call.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "var" / "test-artifacts" / "page"
CHROMIUM = ("chromium", "chromium-browser")
DRIVER = "chromedriver"


def _binaries() -> tuple[str | None, str | None]:
    browser = next((p for p in map(shutil.which, CHROMIUM) if p), None)
    return browser, shutil.which(DRIVER)


def chrome(downloads: Path):
    webdriver = pytest.importorskip("selenium.webdriver")
    browser, driver_path = _binaries()
    if not (browser and driver_path):
        message = "chromium and chromium-driver are not installed (scripts/test.sh installs them)"
        if os.environ.get("RIGFIT_REQUIRE_BROWSER") == "1":
            pytest.fail(message)
        pytest.skip(message)
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = browser
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1280,2000",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                "--no-first-run", "--disable-extensions", "--disable-background-networking"):
        opts.add_argument(arg)
    opts.add_experimental_option("prefs", {"download.default_directory": str(downloads),
                                           "download.prompt_for_download": False,
                                           "safebrowsing.enabled": False})
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=opts, service=Service(executable_path=driver_path))
    driver.execute_cdp_cmd("Browser.setDownloadBehavior", {"behavior": "allow", "downloadPath": str(downloads)})
    return driver


class Shots:
    def __init__(self, driver, folder: Path = ARTIFACTS):
        self.driver, self.folder, self.n = driver, folder, 0
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True, exist_ok=True)

    def take(self, name: str) -> Path:
        self.n += 1
        path = self.folder / f"{self.n:02d}-{name}.png"
        # the whole page: the window is sized to the document's height first
        height = self.driver.execute_script("return document.documentElement.scrollHeight")
        self.driver.set_window_size(1280, max(800, min(int(height) + 120, 4000)))
        assert self.driver.save_screenshot(str(path)), path
        return path


def wait_for(driver, js: str, timeout_s: float, what: str = ""):
    deadline = time.monotonic() + timeout_s
    while True:
        value = driver.execute_script(f"return ({js});")
        if value:
            return value
        if time.monotonic() > deadline:
            state = driver.execute_script("return document.getElementById('error')?.textContent || ''")
            pytest.fail(f"waited {timeout_s} s for {what or js}; the page's error line: {state!r}")
        time.sleep(0.25)


def wait_file(folder: Path, name: str, timeout_s: float) -> Path:
    """A finished download (Chromium writes NAME.crdownload until it is complete)."""
    path = folder / name
    deadline = time.monotonic() + timeout_s
    while not (path.is_file() and path.stat().st_size > 0 and not (folder / f"{name}.crdownload").exists()):
        if time.monotonic() > deadline:
            pytest.fail(f"no download {name} in {timeout_s} s: {sorted(p.name for p in folder.iterdir())}")
        time.sleep(0.25)
    return path


def severe_console(driver) -> list[dict]:
    return [e for e in driver.get_log("browser") if e.get("level") == "SEVERE"]
