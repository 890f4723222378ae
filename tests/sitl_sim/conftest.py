"""Fixtures that run the real `sitl-sim vehicle` process and MAVLink client processes.

Port ranges (fixed, so these tests never meet a developer's SITL on the usual ports):

* SITL test instances 10..49: the vehicle of instance I serves TCP 127.0.0.1:5760 + 10 * I,
  that is TCP 5860..6250 (ArduPilot SITL's own scheme; instances 0..9 are left to people).
* UDP 14600..14999: instance I owns the ten ports 14600 + 10 * (I - 10) .. + 9. The first
  `udp_outs` of them are the vehicle's `--out udp:127.0.0.1:PORT` targets, the rest are spare
  for the test's own listeners (MAVProxy's `--out`, ...).

Every test gets its own instance (a session-wide counter, and a lock file plus a bind probe so
that two pytest runs on one machine never share one). Every client process gets MAVLINK20=1 in
its environment, and so does this process (set before anything imports pymavlink's mavutil).
Vehicles and client processes run in their own sessions and are stopped at teardown, also when
the test fails: SIGTERM, a wait, then SIGKILL of the whole process group.
"""

from __future__ import annotations

import contextlib
import fcntl
import itertools
import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pytest

os.environ["MAVLINK20"] = "1"  # before any import of pymavlink.mavutil in this process

from mavclient import MavClient  # noqa: E402  (needs MAVLINK20 first)

from sitl_sim.procs import stop_group  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
VENV_BIN = ROOT / ".venv" / "bin"
SITL_SIM = VENV_BIN / "sitl-sim"
PYTHON = VENV_BIN / "python"
MAVPROXY = VENV_BIN / "mavproxy.py"

FIRST_INSTANCE, LAST_INSTANCE = 10, 49
TCP_BASE = 5760
UDP_BASE, UDP_PER_INSTANCE = 14600, 10
READY_TIMEOUT_S = 20.0
STOP_TIMEOUT_S = 5.0
LOCK_DIR = Path(tempfile.gettempdir())

_next_instance = itertools.cycle(range(FIRST_INSTANCE, LAST_INSTANCE + 1))


def tcp_port_of(instance: int) -> int:
    return TCP_BASE + 10 * instance


def udp_ports_of(instance: int) -> list[int]:
    first = UDP_BASE + UDP_PER_INSTANCE * (instance - FIRST_INSTANCE)
    return list(range(first, first + UDP_PER_INSTANCE))


def client_env(**extra: str) -> dict[str, str]:
    """The environment of every client process: MAVLink 2, unbuffered Python output."""
    env = dict(os.environ)
    env.update(MAVLINK20="1", PYTHONUNBUFFERED="1")
    # a driver script that imports this conftest (test_mavsdk.py) needs the tests' shared helpers
    shared = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (shared, env.get("PYTHONPATH")) if p)
    env.update(extra)
    return env


def _port_free(kind: int, port: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        if kind == socket.SOCK_STREAM:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT of an earlier test is fine
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _reserve_instance() -> tuple[int, int]:
    """The next free test instance and the fd of its lock file (held until the vehicle stops)."""
    for _ in range(LAST_INSTANCE - FIRST_INSTANCE + 1):
        instance = next(_next_instance)
        fd = os.open(LOCK_DIR / f"sitl-sim-test-instance-{instance}.lock", os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        ports_ok = _port_free(socket.SOCK_STREAM, tcp_port_of(instance)) and all(
            _port_free(socket.SOCK_DGRAM, p) for p in udp_ports_of(instance)
        )
        if ports_ok:
            return instance, fd
        os.close(fd)
    pytest.fail(f"no free SITL test instance in {FIRST_INSTANCE}..{LAST_INSTANCE} (ports or lock files busy)")


class OutputReader:
    """Collects a process's merged stdout/stderr lines in a background thread."""

    def __init__(self, stream, name: str) -> None:
        self.lines: list[tuple[float, str]] = []
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, args=(stream,), name=f"reader-{name}", daemon=True)
        self._thread.start()

    def _run(self, stream) -> None:
        for line in iter(stream.readline, ""):
            with self._cond:
                self.lines.append((time.monotonic(), line.rstrip("\n")))
                self._cond.notify_all()
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def text(self) -> str:
        with self._cond:
            return "\n".join(line for _, line in self.lines)

    def count(self) -> int:
        with self._cond:
            return len(self.lines)

    def wait_for(self, pattern: str, timeout: float, start: int = 0) -> re.Match[str] | None:
        """The first line from index `start` on matching `pattern` (regex search), None on timeout or EOF."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout
        with self._cond:
            index = start
            while True:
                while index < len(self.lines):
                    match = regex.search(self.lines[index][1])
                    if match:
                        return match
                    index += 1
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._closed:
                    return None
                self._cond.wait(remaining)

    def note(self, line: str) -> None:
        """Add a line of our own to the transcript (what a test typed into the process)."""
        with self._cond:
            self.lines.append((time.monotonic(), line))
            self._cond.notify_all()

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)


def _stop_group(proc: subprocess.Popen, timeout: float = STOP_TIMEOUT_S) -> int | None:
    # Children that ignore SIGTERM (MAVProxy can leave one) go with the group either way.
    return stop_group(proc, timeout)


@dataclass
class SitlVehicle:
    """One running `sitl-sim vehicle` process."""

    instance: int
    sysid: int
    speedup: float
    tcp_port: int
    udp_out_ports: list[int]  # the vehicle pushes MAVLink to each of these (--out)
    spare_udp_ports: list[int]  # the rest of this instance's UDP block, for the test's listeners
    params: dict[str, float]
    proc: subprocess.Popen
    output: OutputReader
    argv: list[str]
    _lock_fd: int
    returncode: int | None = field(default=None)

    @property
    def tcp_url(self) -> str:
        return f"tcp:127.0.0.1:{self.tcp_port}"

    @property
    def warmup_s(self) -> float:
        return self.params.get("SIM_EKF_WARMUP", 8.0)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def describe(self) -> str:
        return f"sitl-sim instance {self.instance} ({' '.join(self.argv)})\n--- its output ---\n{self.output.text}"

    def stop(self) -> int | None:
        """Stop it (SIGTERM, then SIGKILL of its group); returns its exit code, None if it had to be killed."""
        if self._lock_fd < 0:
            return self.returncode
        self.returncode = _stop_group(self.proc)
        self.output.join(2.0)
        os.close(self._lock_fd)
        self._lock_fd = -1
        return self.returncode


VehicleFactory = Callable[..., SitlVehicle]


@pytest.fixture
def sitl(request: pytest.FixtureRequest) -> Iterator[VehicleFactory]:
    """A factory: `sitl(speedup=4, params={...}, udp_outs=1, ...)` starts a vehicle of its own instance.

    Keyword arguments: speedup, sysid (default: the instance), params (NAME -> value, given as
    --param), udp_outs (how many --out udp targets, from the instance's UDP block), home
    ("LAT,LON,ALT,HDG"), signing_key (32 bytes), duration (simulated seconds), extra_args.
    Returns once the process printed `SITL READY`; fails the test with its output otherwise.
    """
    started: list[SitlVehicle] = []

    def start(
        *,
        speedup: float = 4.0,
        sysid: int | None = None,
        params: dict[str, float] | None = None,
        udp_outs: int = 1,
        home: str | None = None,
        signing_key: bytes | None = None,
        duration: float | None = None,
        extra_args: Sequence[str] = (),
    ) -> SitlVehicle:
        instance, lock_fd = _reserve_instance()
        udp = udp_ports_of(instance)
        params = dict(params or {})
        argv = [str(SITL_SIM), "vehicle", "--instance", str(instance), "--speedup", f"{speedup:g}"]
        if sysid is not None:
            argv += ["--sysid", str(sysid)]
        for port in udp[:udp_outs]:
            argv += ["--out", f"udp:127.0.0.1:{port}"]
        for name, value in params.items():
            argv += ["--param", f"{name}={value:g}"]
        if home is not None:
            argv += ["--home", home]
        if signing_key is not None:
            argv += ["--signing-key", signing_key.hex()]
        if duration is not None:
            argv += ["--duration", f"{duration:g}"]
        argv += list(extra_args)
        proc = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=client_env(),
            cwd=ROOT,
            start_new_session=True,
        )
        vehicle = SitlVehicle(
            instance=instance,
            sysid=sysid if sysid is not None else max(instance, 1),
            speedup=speedup,
            tcp_port=tcp_port_of(instance),
            udp_out_ports=udp[:udp_outs],
            spare_udp_ports=udp[udp_outs:],
            params=params,
            proc=proc,
            output=OutputReader(proc.stdout, f"sitl-{instance}"),
            argv=argv,
            _lock_fd=lock_fd,
        )
        started.append(vehicle)
        if vehicle.output.wait_for(r"^SITL READY", READY_TIMEOUT_S) is None:
            rc = vehicle.stop()
            pytest.fail(f"no 'SITL READY' within {READY_TIMEOUT_S} s (exit code {rc})\n{vehicle.describe()}")
        return vehicle

    yield start
    failed = getattr(request.node, "rep_call", None) is not None and request.node.rep_call.failed
    for vehicle in reversed(started):
        vehicle.stop()
        if failed:
            sys.stderr.write(f"\n{vehicle.describe()}\n")


@dataclass
class ClientProcess:
    """A MAVLink client (MAVProxy, a MAVSDK script) in its own session, driven through stdin."""

    name: str
    proc: subprocess.Popen
    output: OutputReader
    argv: list[str]

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.output.note(f">>> {line}")  # the transcript shows what was typed
        try:
            self.proc.stdin.write(line + "\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError) as exc:
            pytest.fail(f"{self.name} no longer reads its stdin ({exc})\n{self.describe()}")

    def expect(self, pattern: str, timeout: float, start: int = 0) -> re.Match[str]:
        match = self.output.wait_for(pattern, timeout, start)
        if match is None:
            state = "running" if self.proc.poll() is None else f"exited with {self.proc.returncode}"
            pytest.fail(f"{self.name}: no line matching {pattern!r} within {timeout:g} s ({state})\n{self.describe()}")
        return match

    def describe(self) -> str:
        return f"--- {self.name} ({' '.join(self.argv)}) output ---\n{self.output.text}"

    def stop(self) -> int | None:
        if self.proc.stdin is not None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
        rc = _stop_group(self.proc)
        self.output.join(2.0)
        return rc


ClientFactory = Callable[..., ClientProcess]


@pytest.fixture
def client_process(request: pytest.FixtureRequest) -> Iterator[ClientFactory]:
    """A factory: `client_process(name, argv, env_extra={})` starts a client; killed as a group at teardown."""
    started: list[ClientProcess] = []

    def start(name: str, argv: Sequence[str], env_extra: dict[str, str] | None = None, cwd: Path | None = None):
        proc = subprocess.Popen(
            list(argv),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=client_env(**(env_extra or {})),
            cwd=cwd or ROOT,
            start_new_session=True,
        )
        client = ClientProcess(name, proc, OutputReader(proc.stdout, name), list(argv))
        started.append(client)
        return client

    yield start
    failed = getattr(request.node, "rep_call", None) is not None and request.node.rep_call.failed
    for client in reversed(started):
        client.stop()
        if failed:
            sys.stderr.write(f"\n{client.describe()}\n")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "sitl_mismatch: shows where sitl_sim differs from ArduCopter (reported as a bug); runs last"
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Tests that show a known sitl_sim mismatch run after all the others, so `-x` stops on them last."""
    items[:] = sorted(items, key=lambda item: item.get_closest_marker("sitl_mismatch") is not None)


@pytest.hookimpl(tryfirst=True, hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Iterator[None]:
    """Remember each phase's report on the item, so fixtures can tell a failed test at teardown."""
    outcome = yield
    report = outcome.get_result()
    setattr(item, f"rep_{report.when}", report)


MavFactory = Callable[..., MavClient]


@pytest.fixture
def mav() -> Iterator[MavFactory]:
    """A factory of pymavlink clients (mavclient.MavClient), all closed at teardown.

    `mav(vehicle)` connects over the vehicle's TCP port and waits for its first HEARTBEAT;
    `mav(vehicle, url="udpin:127.0.0.1:P")` listens on a UDP port; other keywords go to MavClient."""
    clients: list[MavClient] = []

    def connect(vehicle: SitlVehicle, url: str | None = None, wait_heartbeat: bool = True, **kwargs) -> MavClient:
        client = MavClient(url or vehicle.tcp_url, vehicle.sysid, vehicle.speedup, wait_heartbeat=False, **kwargs)
        clients.append(client)
        if wait_heartbeat:
            try:
                client.wait_message("HEARTBEAT", wall_timeout=10.0)
            except AssertionError as exc:
                pytest.fail(f"no HEARTBEAT on {client.url}: {exc}\n{vehicle.describe()}")
        return client

    yield connect
    for client in clients:
        with contextlib.suppress(Exception):
            client.close()
