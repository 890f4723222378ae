"""`sitl-sim`: entry point; the vehicle and fleet commands arrive with the SITL (issue 3)."""

from __future__ import annotations

import click


@click.group()
def main() -> None:
    """Bundled SITL fleet (not yet built: see the project's issues)."""
