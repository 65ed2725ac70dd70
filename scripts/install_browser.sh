#!/usr/bin/env bash
# Debian's chromium and chromium-driver for the page's browser test (tests/api/test_page_browser.py), when
# either is missing (idempotent; apt-get as root, else sudo -n). A failed install is one line on stderr and
# exit 0: the test then skips, or fails where RIGFIT_REQUIRE_BROWSER=1 (CI).
set -uo pipefail
if command -v chromedriver >/dev/null && { command -v chromium >/dev/null || command -v chromium-browser >/dev/null; }; then
  exit 0
fi
if ! command -v apt-get >/dev/null; then
  echo "[install] no apt-get to install chromium: the browser test will skip (or fail in CI)" >&2; exit 0
fi
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo -n"
export DEBIAN_FRONTEND=noninteractive
echo "[install] apt-get install chromium chromium-driver"
$SUDO apt-get install -y -q chromium chromium-driver >/dev/null \
  || { $SUDO apt-get update -q >/dev/null && $SUDO apt-get install -y -q chromium chromium-driver >/dev/null; } \
  || echo "[install] could not install chromium: the browser test will skip (or fail in CI)" >&2
exit 0
