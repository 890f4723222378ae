"""Waiting on a MAVLink client in simulated time, with a wall-clock cap: one loop for the
SITL tests' MavClient and the companion tests' Pilot."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol, TypeVar

T = TypeVar("T")


class SimClient(Protocol):
    sim_time: float | None
    conn: object  # a pymavlink connection: select(seconds)

    def pump(self) -> object: ...

    def wall_cap(self, sim_seconds: float) -> float: ...


def wait_sim(
    client: SimClient,
    predicate: Callable[[], T],
    sim_timeout: float,
    wall_timeout: float | None,
    timeout: Callable[[], Exception],
) -> T:
    """Pump `client` until `predicate()` is truthy and return its value. Raises `timeout()` after
    `sim_timeout` s of simulated time (from time_boot_ms) or, whichever comes first, `wall_timeout`
    (default: client.wall_cap(sim_timeout)) s of wall time."""
    client.pump()
    sim0 = client.sim_time
    wall_end = time.monotonic() + (wall_timeout if wall_timeout is not None else client.wall_cap(sim_timeout))
    while True:
        value = predicate()
        if value:
            return value
        if sim0 is None:
            sim0 = client.sim_time
        sim_over = sim0 is not None and client.sim_time is not None and client.sim_time - sim0 > sim_timeout
        if sim_over or time.monotonic() > wall_end:
            raise timeout()
        client.conn.select(0.01)
        client.pump()
