"""The ``cellctl`` command. Each area registers its own verbs; this file only assembles them."""

from __future__ import annotations

import sys

import typer

from cellctl.errors import CellError

app = typer.Typer(
    name="cellctl",
    help="Robot cell that learns to grasp compliant food from demonstrations.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _register() -> None:
    from cellctl import ops_cli
    from drivers import cli as drivers_cli
    from policies import cli as policies_cli

    policies_cli.register(app)
    drivers_cli.register(app)
    ops_cli.register(app)


def main(argv: list[str] | None = None) -> int:
    _register()
    try:
        app(args=argv, standalone_mode=False)
    except CellError as err:
        typer.echo(f"error: {err.message}", err=True)
        return 2
    except typer.Exit as ex:
        return int(ex.exit_code or 0)
    except typer.Abort:
        typer.echo("aborted", err=True)
        return 130
    except Exception as err:  # click usage errors
        import click

        if isinstance(err, click.ClickException):
            err.show()
            return int(err.exit_code)
        raise
    return 0


if __name__ == "__main__":
    sys.exit(main())
