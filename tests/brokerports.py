"""TCP ports for the tests' MQTT brokers: 15450..15499 (15499 is the launcher test's own), each
locked by a lock file for as long as a test holds it and probed free, so that two pytest runs
on one machine never share one."""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

BROKER_PORTS = range(15450, 15499)
LOCK_DIR = Path(tempfile.gettempdir())


def port_free(kind: int, port: int) -> bool:
    """Nobody holds `port` (socket.SOCK_STREAM or SOCK_DGRAM) on 127.0.0.1."""
    with socket.socket(socket.AF_INET, kind) as s:
        if kind == socket.SOCK_STREAM:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@contextlib.contextmanager
def tcp_ports(n: int) -> Iterator[list[int]]:
    """n ports of BROKER_PORTS, each free and locked for this process until the end of the block."""
    fds, ports = [], []
    try:
        for port in BROKER_PORTS:
            if len(ports) == n:
                break
            fd = os.open(LOCK_DIR / f"ndmpc-test-broker-{port}.lock", os.O_CREAT | os.O_RDWR, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                continue
            if not port_free(socket.SOCK_STREAM, port):
                os.close(fd)
                continue
            fds.append(fd)
            ports.append(port)
        if len(ports) < n:
            pytest.fail(f"no {n} free TCP ports in {BROKER_PORTS.start}..{BROKER_PORTS.stop - 1}")
        yield ports
    finally:
        for fd in fds:
            os.close(fd)
