"""CURVE on the daemon's ZeroMQ sockets (issue 11, item 8): an allowed client
is served, a client without the keys never reaches the daemon; binding
beyond loopback without CURVE is warned about."""

from __future__ import annotations

import logging
import time

import pytest
import zmq
import zmq.auth

from tests.stream.helpers import FakeIndex, FakeMatcher
from torquematch.index.errors import TransportError
from torquematch.stream.daemon import Daemon
from torquematch.stream.security import Curve, is_loopback, warn_if_exposed
from torquematch.stream.server import Server

LOOPBACK = "tcp://127.0.0.1:0"


def _serve_for(server: Server, seconds_budget: float, until) -> None:
    deadline = time.monotonic() + seconds_budget
    while time.monotonic() < deadline and not until():
        if server.pull.poll(20):
            server.dispatch(server.pull, 100)


def test_curve_admits_known_clients_only(tmp_path):
    keys, clients = tmp_path / "keys", tmp_path / "clients"
    keys.mkdir()
    clients.mkdir()
    server_pub, server_secret = zmq.auth.create_certificates(str(keys), "server")
    client_pub, client_secret = zmq.auth.create_certificates(str(clients), "client")
    _, stranger_secret = zmq.auth.create_certificates(str(keys), "stranger")  # not in the clients folder
    daemon = Daemon(FakeIndex(), matcher_factory=FakeMatcher)
    with Server(daemon, LOOPBACK, LOOPBACK, curve=Curve(server_secret, str(clients))) as server:
        ready = server.bind()
        spub, _ = zmq.auth.load_certificate(server_pub)
        ctx = zmq.Context.instance()

        def client(secret_file):
            sock = ctx.socket(zmq.PUSH)
            sock.setsockopt(zmq.LINGER, 0)
            if secret_file is not None:
                pub, sec = zmq.auth.load_certificate(secret_file)
                sock.curve_publickey, sock.curve_secretkey, sock.curve_serverkey = pub, sec, spub
            sock.connect(ready["zmq_in"])
            return sock

        plain, stranger, known = client(None), client(stranger_secret), client(client_secret)
        try:
            for s in (plain, stranger):
                try:  # a refused handshake leaves no peer to queue for: the send may not even be accepted
                    s.send(b"\xc1from an unauthenticated peer", zmq.NOBLOCK)
                except zmq.Again:
                    pass
            known.send(b"\xc1from the known client")
            _serve_for(server, 20.0, lambda: daemon.messages >= 1)
            _serve_for(server, 0.5, lambda: False)  # a little longer: the others must still not arrive
            assert daemon.messages == 1 and daemon.error_counts(None) == {"bad_msgpack": 1}
        finally:
            for s in (plain, stranger, known):
                s.close(0)


def test_bad_key_files_are_one_line(tmp_path):
    daemon = Daemon(FakeIndex(), matcher_factory=FakeMatcher)
    with Server(daemon, LOOPBACK, LOOPBACK, curve=Curve(str(tmp_path / "none.key_secret"), str(tmp_path))) as server:
        with pytest.raises(TransportError, match="none.key_secret: no such certificate file"):
            server.bind()


def test_non_loopback_binds_without_curve_are_warned(caplog):
    assert is_loopback("tcp://127.0.0.1:5555") and is_loopback("tcp://[::1]:5") and is_loopback("ipc:///tmp/x")
    assert (
        not is_loopback("tcp://0.0.0.0:5555")
        and not is_loopback("tcp://*:5555")
        and not is_loopback("tcp://10.1.2.3:1")
    )
    with caplog.at_level(logging.WARNING, logger="torquematch.daemon"):
        warn_if_exposed("tcp://0.0.0.0:5555", None)
        warn_if_exposed("tcp://127.0.0.1:5555", None)
        warn_if_exposed("tcp://0.0.0.0:5556", Curve("a", "b"))
    assert [r.message.split()[0] for r in caplog.records] == ["tcp://0.0.0.0:5555"]
