"""Fuzz every operation of the published OpenAPI schema (schemathesis, bounded examples): never a 500.

The app runs in process (ASGI) on a fresh data directory with a real SQLite store and a valid API key, so
generated requests get past authentication and exercise validation, lookups and limits. Each answer must
not be a server error, and every error must carry the contract's body {"error": {"code", "message"}}.
"""

from __future__ import annotations

import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, settings  # noqa: E402

from rigfit_api.main import create_app  # noqa: E402
from rigfit_api.settings import Settings  # noqa: E402
from rigfit_api.store import Store  # noqa: E402

EXAMPLES = 40  # per operation: bounded, so the whole run stays well under a minute


@pytest.fixture(scope="module")
def fuzz_app(tmp_path_factory):
    data = tmp_path_factory.mktemp("fuzz-data")
    store = Store.open(None, data)
    store.create_schema()
    key = store.create_key("fuzz")
    app = create_app(Settings(data=data, max_upload_mb=2), store=store)
    yield app, key
    store.close()


def _operations(app):
    schema = schemathesis.openapi.from_asgi("/api/v1/openapi.json", app)
    return [r.ok() for r in schema.get_all_operations()]


def test_the_schema_lists_every_contract_route(fuzz_app):
    labels = {op.label for op in _operations(fuzz_app[0])}
    assert "GET /health" in labels or "GET /api/v1/health" in labels
    for want in ("POST /api/v1/rigs", "GET /api/v1/rigs", "GET /api/v1/rigs/{rig_id}",
                 "DELETE /api/v1/rigs/{rig_id}", "POST /api/v1/jobs", "GET /api/v1/jobs", "GET /api/v1/jobs/{job_id}",
                 "GET /api/v1/jobs/{job_id}/events", "GET /api/v1/jobs/{job_id}/animation",
                 "GET /api/v1/rigs/{rig_id}/neutral.png", "GET /api/v1/jobs/{job_id}/frames/{n}/preview.png",
                 "POST /api/v1/jobs/{job_id}/cancel"):
        assert want in labels, (want, sorted(labels))


def test_no_operation_answers_a_server_error(fuzz_app):
    """(hypothesis drives each operation's strategy directly; schemathesis' pytest plugin needs pytest < 9)"""
    from hypothesis import given

    app, key = fuzz_app
    failures = []
    for op in _operations(app):
        @given(case=op.as_strategy())
        @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        def run(case):
            case.headers = {**(case.headers or {}), "X-API-Key": key}
            response = case.call()
            if response.status_code >= 500:
                failures.append(f"{case.method} {case.formatted_path}: {response.status_code} {response.text[:300]}")
            elif response.status_code >= 400:
                body = response.json()
                if not (set(body) == {"error"} and {"code", "message"} <= set(body["error"])):
                    failures.append(f"{case.method} {case.formatted_path}: error body {body}")

        run()
    assert not failures, "\n".join(failures[:10])
