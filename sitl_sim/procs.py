"""Child processes that die with their parent and are stopped with their whole group."""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess

PR_SET_PDEATHSIG = 1


def pdeathsig() -> None:
    """In the child, before exec (`preexec_fn`): SIGTERM when the thread that started it dies."""
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def stop_group(proc: subprocess.Popen, timeout: float) -> int | None:
    """SIGTERM a process that leads its own session, wait up to `timeout`, then SIGKILL its
    whole group (children that ignore SIGTERM go too). Its exit code; None if it was killed."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout)
    rc = proc.poll()
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    if rc is None:
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout)
    return rc
