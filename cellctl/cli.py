"""The ``cellctl`` command. Each area registers its own verbs; this file only assembles them."""

from __future__ import annotations

import sys
from typing import Any

import typer

from cellctl.core.errors import CellError

app = typer.Typer(
    name="cellctl",
    help="Robot cell that learns to grasp compliant food from demonstrations.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
    """Robot cell that learns to grasp compliant food from demonstrations."""


def _flags_read_as_flags() -> None:
    """typer 0.29's rich help prints ``<bool>`` after every flag (``--json <bool>``), as if it
    took a value; a flag takes none. Show no type for flags (their name says it all), as the
    plain help and click do; every other option keeps its metavar."""
    from typer.core import TyperOption

    original = TyperOption.display_type_rich
    if getattr(original, "_flags_fixed", False):
        return

    def display_type_rich(self: TyperOption, ctx: Any) -> str | None:
        if self.is_flag and not self.count:
            return None
        return original(self, ctx)

    display_type_rich._flags_fixed = True  # type: ignore[attr-defined]
    TyperOption.display_type_rich = display_type_rich  # type: ignore[method-assign]


def _register() -> None:
    _flags_read_as_flags()
    from cellctl import doctor, ops_cli, teach_cli
    from cellctl import run as run_cli
    from cellctl.experiment import cli as experiment_cli
    from cellctl.faults import cli as faults_cli
    from cellctl.security import cli as security_cli
    from cellctl.teleop import cli as teleop_cli
    from drivers import cli as drivers_cli
    from policies import cli as policies_cli

    policies_cli.register(app)
    drivers_cli.register(app)
    ops_cli.register(app)
    teach_cli.register(app)
    run_cli.register(app)
    security_cli.register(app)
    teleop_cli.register(app)
    doctor.register(app)
    experiment_cli.register(app)
    faults_cli.register(app)


def main(argv: list[str] | None = None) -> int:
    """Entry point. A CellError becomes one clear line on stderr and exit code 2 (no traceback)."""
    _register()
    try:
        app(args=argv, prog_name="cellctl")
    except SystemExit as ex:
        return int(ex.code or 0) if not isinstance(ex.code, str) else 1
    except CellError as err:
        typer.echo(f"error: {err.message}", err=True)
        return 2
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        return 130
    return 0


@app.command("version")
def version() -> None:
    """Print the cellctl version."""
    from cellctl import __version__

    typer.echo(__version__)


if __name__ == "__main__":
    sys.exit(main())
