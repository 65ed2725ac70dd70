"""CURVE security for the render pool: key files, and applying them to ZeroMQ sockets.

`rigfit curve keygen --out DIR` writes three key pairs (ZeroMQ certificate files):

    DIR/broker.key  DIR/broker.key_secret     the broker's pair: workers and clients need broker.key
    DIR/worker.key  DIR/worker.key_secret     one pair shared by render workers
    DIR/client.key  DIR/client.key_secret     one pair shared by clients (trainers, the gateway, `rigfit fit`)
    DIR/authorized/worker.key, client.key     the public keys the broker lets in

A broker bound to anything but a loopback address must run with CURVE (`require_curve`); a peer whose key
is not in `authorized/` is refused by the ZAP handler and logged at WARNING on "rigfit.curve".
"""

from __future__ import annotations

import ipaddress
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

from .errors import RigfitError

log = logging.getLogger("rigfit.curve")
ROLES = ("broker", "worker", "client")
ZAP_DOMAIN = "rigfit"


class SecurityError(RigfitError):
    """Missing or unusable CURVE keys, or an exposed bind without them."""


def keygen(out_dir: str | Path) -> dict[str, Path]:
    """Create the three key pairs and the authorized/ folder; returns {role: public key path}."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "authorized").mkdir(exist_ok=True)
    made = {}
    for role in ROLES:
        public, secret = zmq.auth.create_certificates(str(out), role)
        Path(secret).chmod(0o600)
        made[role] = Path(public)
        if role != "broker":
            shutil.copy(public, out / "authorized" / f"{role}.key")
    return made


def _load(path: Path, secret: bool) -> tuple[bytes, bytes | None]:
    if not path.is_file():
        raise SecurityError(f"CURVE key file {path} is missing: run `rigfit curve keygen --out {path.parent}`")
    try:
        return zmq.auth.load_certificate(str(path))
    except (ValueError, OSError) as e:
        raise SecurityError(f"{path} is not a ZeroMQ certificate ({e})") from None


def is_loopback(address: str) -> bool:
    """True for tcp://127.x.x.x / [::1] / localhost and for ipc:// and inproc:// endpoints."""
    url = urlparse(address)
    if url.scheme in ("ipc", "inproc"):
        return True
    host = (url.hostname or "").strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a name or an interface (`*`, eth0): treat as exposed


@dataclass
class ServerSecurity:
    """The broker's side: its own key pair and the folder of public keys it accepts."""

    public: bytes
    secret: bytes
    authorized: Path

    def apply(self, sock: zmq.Socket) -> None:
        sock.zap_domain = ZAP_DOMAIN.encode()
        sock.curve_publickey = self.public
        sock.curve_secretkey = self.secret
        sock.curve_server = True

    def start_authenticator(self, context: zmq.Context) -> ThreadAuthenticator:
        auth = _LoggingAuthenticator(context, log=log)
        auth.start()
        auth.configure_curve(domain=ZAP_DOMAIN, location=str(self.authorized))
        return auth


@dataclass
class ClientSecurity:
    """A worker's or client's side: its key pair and the broker's public key."""

    public: bytes
    secret: bytes
    server_public: bytes

    def apply(self, sock: zmq.Socket) -> None:
        sock.curve_publickey = self.public
        sock.curve_secretkey = self.secret
        sock.curve_serverkey = self.server_public


class _LoggingAuthenticator(ThreadAuthenticator):
    """pyzmq's authenticator logs refusals at DEBUG; an operator needs them at WARNING."""

    def __init__(self, context, log):
        super().__init__(context, log=log)

    def start(self) -> None:
        super().start()
        inner = self.thread.authenticator
        send = inner._send_zap_reply

        def reply(request_id, status_code, status_text, user_id="anonymous"):
            if status_code != b"200":
                log.warning("refused a peer: %s", status_text.decode(errors="replace"))
            return send(request_id, status_code, status_text, user_id)

        inner._send_zap_reply = reply


def server_security(curve_dir: str | Path) -> ServerSecurity:
    d = Path(curve_dir)
    public, secret = _load(d / "broker.key_secret", True)
    if not (d / "authorized").is_dir():
        raise SecurityError(f"{d}/authorized is missing: it holds the public keys the broker accepts")
    return ServerSecurity(public, secret, d / "authorized")


def client_security(curve_dir: str | Path, role: str) -> ClientSecurity:
    """Keys for `role` (worker or client) from curve_dir, plus the broker's public key."""
    d = Path(curve_dir)
    public, secret = _load(d / f"{role}.key_secret", True)
    server_public, _ = _load(d / "broker.key", False)
    return ClientSecurity(public, secret, server_public)


def require_curve(address: str, curve_dir: str | Path | None) -> ServerSecurity | None:
    """The broker's bind policy: loopback may go plain; anything else needs keys (SecurityError)."""
    if curve_dir:
        return server_security(curve_dir)
    if not is_loopback(address):
        raise SecurityError(f"binding {address} exposes the render pool beyond this machine: pass --curve-dir DIR "
                            "with keys from `rigfit curve keygen --out DIR`, or bind 127.0.0.1")
    return None
