"""CLI verbs of this area (registered by cellctl.cli)."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add this area's commands to the ``cellctl`` app."""
