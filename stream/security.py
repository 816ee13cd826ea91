"""Exposure: ZeroMQ CURVE encryption and client authentication for the
daemon's sockets, and a warning when a socket is bound beyond loopback
without it.

Keys are ZeroMQ certificate files (``zmq.auth.create_certificates`` or
``python -m torquematch.stream.security DIR NAME`` writes ``NAME.key`` and
``NAME.key_secret``). The server loads its secret certificate; clients are
allowed when their public certificate is in the clients folder. A client sets
``curve_serverkey`` (the server's public key), its own key pair, and connects
as usual; without them its connection is refused by the handshake and no
message of it reaches the daemon.
"""

from __future__ import annotations

import ipaddress
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..index.errors import TransportError

log = logging.getLogger("torquematch.daemon")


@dataclass(frozen=True)
class Curve:
    """The server's secret certificate file and the folder of allowed client public certificates."""

    secret_file: str
    clients_dir: str


def load_keys(path: str, secret: bool) -> tuple[bytes, bytes | None]:
    """(public, secret) keys of a ZeroMQ certificate file (TransportError naming it)."""
    import zmq.auth

    p = Path(path)
    if not p.is_file():
        raise TransportError(f"{path}: no such certificate file")
    try:
        public, secret_key = zmq.auth.load_certificate(str(p))
    except (ValueError, OSError) as exc:
        raise TransportError(f"{path}: not a ZeroMQ certificate ({exc})") from None
    if secret and secret_key is None:
        raise TransportError(f"{path}: holds no secret key (pass the .key_secret file)")
    return public, secret_key


class CurveServer:
    """Authenticator thread + the socket options of a CURVE server."""

    def __init__(self, ctx: Any, curve: Curve):
        from zmq.auth.thread import ThreadAuthenticator

        if not Path(curve.clients_dir).is_dir():
            raise TransportError(f"{curve.clients_dir}: no such folder of client certificates")
        self.public, self.secret = load_keys(curve.secret_file, secret=True)
        self.auth = ThreadAuthenticator(ctx, log=logging.getLogger("torquematch.auth"))
        self.auth.start()
        self.auth.configure_curve(domain="*", location=str(curve.clients_dir))

    def configure(self, sock: Any) -> None:
        """Make ``sock`` a CURVE server (before it binds)."""
        sock.curve_secretkey = self.secret
        sock.curve_publickey = self.public
        sock.curve_server = True

    def stop(self) -> None:
        self.auth.stop()


def is_loopback(address: str) -> bool:
    """True for tcp://127.x / [::1] / localhost, ipc:// and inproc:// addresses."""
    if not address.startswith("tcp://"):
        return True
    host = address[len("tcp://") :].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # an interface name or "*": every interface
        return False


def warn_if_exposed(address: str, curve: Curve | None) -> None:
    if curve is None and not is_loopback(address):
        log.warning("%s is reachable beyond this machine without authentication: any peer can send streams and "
                    "read reports (use --curve-secret and --curve-clients)", address)  # fmt: skip


def main() -> None:  # python -m torquematch.stream.security DIR NAME
    import sys

    import zmq.auth

    folder, name = sys.argv[1], sys.argv[2]
    Path(folder).mkdir(parents=True, exist_ok=True)
    pub, sec = zmq.auth.create_certificates(folder, name)
    print(f"wrote {pub} and {sec}")


if __name__ == "__main__":
    main()
