"""CURVE on an exposed bind: keys from `rigfit curve keygen`; peers without the right key are refused and logged.

The broker binds 0.0.0.0 and every peer connects through 127.0.0.1: no traffic leaves loopback.
"""

from __future__ import annotations

import logging
import stat
import subprocess

import pytest

from conftest import rigfit_cli, subprocess_env
from pool_helpers import fake_registration, fake_workers, free_port, running_broker, wait_for
from rigfit_proto.client import RenderPool, RenderPoolError
from rigfit_proto.curve import SecurityError, client_security, keygen, require_curve
from rigfit_proto.pose import Pose


@pytest.fixture
def keys(tmp_path):
    out = tmp_path / "keys"
    proc = subprocess.run([str(rigfit_cli()), "curve", "keygen", "--out", str(out)], capture_output=True, text=True,
                          timeout=60, env=subprocess_env())
    assert proc.returncode == 0, proc.stderr
    for role in ("broker", "worker", "client"):
        assert (out / f"{role}.key").is_file()
        assert stat.S_IMODE((out / f"{role}.key_secret").stat().st_mode) == 0o600
    assert sorted(p.name for p in (out / "authorized").iterdir()) == ["client.key", "worker.key"]
    return out


def test_exposed_bind_needs_keys(tmp_path):
    with pytest.raises(SecurityError, match="--curve-dir"):
        require_curve("tcp://0.0.0.0:5555", None)
    assert require_curve("tcp://127.0.0.1:5555", None) is None
    proc = subprocess.run([str(rigfit_cli()), "broker", "--bind", f"tcp://0.0.0.0:{free_port()}"],
                          capture_output=True, text=True, timeout=60, env=subprocess_env())
    assert proc.returncode == 1 and proc.stderr.strip().startswith("rigfit: error:") and "--curve-dir" in proc.stderr


def test_curve_peers_with_keys_work_others_are_refused(keys, tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="rigfit.curve")
    port = free_port()
    security = require_curve(f"tcp://0.0.0.0:{port}", keys)
    with running_broker(f"tcp://0.0.0.0:{port}", security=security):
        local = f"tcp://127.0.0.1:{port}"
        with fake_workers(local, 1, tmp=tmp_path, extra=("--curve-dir", str(keys))), \
                RenderPool(local, timeout_s=5, security=client_security(keys, "client")) as pool:
            wait_for(pool, workers=1)
            rig = pool.add_rig(fake_registration(tmp_path / "reg"))
            assert len(pool.render(rig, [Pose()])) == 1

            with RenderPool(local, timeout_s=1.5) as plain:  # no CURVE at all: the handshake never completes
                with pytest.raises(RenderPoolError, match="no answer"):
                    plain.status()
            stranger_keys = tmp_path / "stranger"
            keygen(stranger_keys)  # a valid pair the broker does not know (and another broker key)
            wrong = client_security(stranger_keys, "client")
            wrong.server_public = client_security(keys, "client").server_public
            with RenderPool(local, timeout_s=1.5, security=wrong) as stranger:
                with pytest.raises(RenderPoolError, match="no answer"):
                    stranger.status()
            # a worker with an unknown key never joins
            with fake_workers(local, 1, tmp=tmp_path / "w2", extra=("--curve-dir", str(stranger_keys))):
                import time

                time.sleep(1.0)
                assert pool.status().workers == 1
    assert any("refused a peer: Unknown key" in r.getMessage() for r in caplog.records)
