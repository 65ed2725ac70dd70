"""The studio page's files as the gateway serves them (in-process app, no browser): GET / is the page, every
ES module import of the page and its vendored libraries resolves (through the page's import map) to a file
the gateway serves, a missing file is the usual JSON 404, and nothing here needs a key or names a CDN.
"""

from __future__ import annotations

import json
import re
from urllib.parse import urljoin

import pytest
from fastapi.testclient import TestClient

from rigfit_api.api.routes.page import STATIC_DIR
from rigfit_api.main import create_app
from rigfit_api.settings import Settings

IMPORT = re.compile(r"""(?:\bimport\s*(?:[\w*{}\s,$]+\s*from\s*)?|\bexport\s*[\w*{}\s,$]+\s*from\s*|\bimport\s*\()\s*["']([^"']+)["']""")


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    data = tmp_path_factory.mktemp("data")
    with TestClient(create_app(Settings(data=data, database=None, broker=None))) as c:
        yield c


def _import_map(html: str) -> dict[str, str]:
    block = re.search(r'<script type="importmap">(.*?)</script>', html, re.S)
    assert block, "index.html has no import map"
    return json.loads(block.group(1))["imports"]


def _resolve(spec: str, base: str, imports: dict[str, str]) -> str:
    url = spec if not spec.startswith(".") and not spec.startswith("/") else urljoin(base, spec)
    if url in imports:
        return imports[url]
    for prefix, target in imports.items():
        if prefix.endswith("/") and url.startswith(prefix):
            return target + url[len(prefix):]
    assert url.startswith("/"), f"{base}: bare import {spec!r} is not in the import map"
    return url


def test_root_serves_the_page_without_a_key(client):
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "<title>rigfit studio</title>" in r.text
    assert not re.search(r"(src|href)=\"(https?:)?//", r.text), "the page loads something from another host"


def test_every_module_import_resolves_to_a_served_file(client):
    html = client.get("/").text
    imports = _import_map(html)
    todo = re.findall(r'<script type="module" src="([^"]+)"', html)
    assert todo == ["/static/js/app.js"]
    seen = set()
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        r = client.get(path)
        assert r.status_code == 200, f"{path}: {r.status_code}"
        assert "javascript" in r.headers["content-type"], (path, r.headers["content-type"])
        for spec in IMPORT.findall(r.text):
            todo.append(_resolve(spec, path, imports))
    for needed in ("/static/vendor/three/three.module.min.js", "/static/vendor/three/three.core.min.js",
                   "/static/vendor/three/addons/loaders/GLTFLoader.js", "/static/vendor/fetch-event-source/parse.js"):
        assert needed in seen, (needed, sorted(seen))


def test_stylesheet_and_licences_are_served(client):
    assert client.get("/static/style.css").status_code == 200
    for lic in ("three/LICENSE", "fetch-event-source/LICENSE"):
        assert "MIT" in client.get(f"/static/vendor/{lic}").text, lic


def test_a_missing_static_file_is_a_json_404(client):
    r = client.get("/static/js/nothing.js")
    assert r.status_code == 404
    assert r.json()["error"]["code"] == "not_found"
    assert str(STATIC_DIR) not in r.text


def test_the_page_never_sends_the_key_in_a_url():
    for js in (STATIC_DIR / "js").glob("*.js"):
        text = js.read_text()
        assert "localStorage" not in text, js.name
        assert not re.search(r"[?&](api_?key|key|token)=", text, re.I), js.name


def test_package_data_ships_every_static_file():
    """A non-editable install (the Dockerfile's) ships only what pyproject's package-data globs name."""
    import tomllib

    pyproject = STATIC_DIR.parents[1] / "pyproject.toml"
    patterns = tomllib.loads(pyproject.read_text())["tool"]["setuptools"]["package-data"]["rigfit_api"]
    package = STATIC_DIR.parent
    shipped = {p for pattern in patterns for p in package.glob(pattern) if p.is_file()}
    files = {p for p in STATIC_DIR.rglob("*") if p.is_file()}
    assert files and files <= shipped, sorted(str(p.relative_to(package)) for p in files - shipped)
