"""Helpers for tests that run `sitl-sim fleet run` as a subprocess."""

from __future__ import annotations

import os
import sys
from pathlib import Path


def sitl_sim() -> list[str]:
    script = Path(sys.executable).parent / "sitl-sim"
    if script.exists():
        return [str(script)]
    return [sys.executable, "-c", "from sitl_sim.cli import main; main()"]


def ours(tmp_path: Path) -> list[tuple[int, str]]:
    """Live processes whose command line names tmp_path (the launcher's children do)."""
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            cmd = (Path("/proc") / pid / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            stat = (Path("/proc") / pid / "stat").read_text()
        except OSError:
            continue
        if str(tmp_path) in cmd and ") Z " not in stat:  # zombies are already gone
            found.append((int(pid), cmd))
    return found
