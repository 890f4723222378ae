"""The per-tick flight log: JSON lines, each record one write() of a whole line.

A crash can cut at most the line being written; `read_flight_log` skips an unterminated
last line, so every record that was complete is readable. Files are fsynced about once a
second, not per record, so logging never stalls the control loop on a slow SD card.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

FSYNC_EVERY_S = 1.0


def _plain(v):
    if isinstance(v, np.ndarray):
        return [_plain(x) for x in v.tolist()]
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


class FlightLog:
    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self._last_sync = time.monotonic()
        self.records = 0

    def write(self, record: dict) -> None:
        line = json.dumps(_plain(record), separators=(",", ":"), allow_nan=False) + "\n"
        os.write(self._fd, line.encode())
        self.records += 1
        now = time.monotonic()
        if now - self._last_sync >= FSYNC_EVERY_S:
            os.fsync(self._fd)
            self._last_sync = now

    def close(self) -> None:
        if self._fd >= 0:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_flight_log(path: Path) -> Iterator[dict]:
    """Every complete record; a cut last line (a crash mid-write) is skipped."""
    with open(path, "rb") as fh:
        for raw in fh:
            if not raw.endswith(b"\n"):
                return
            yield json.loads(raw)
