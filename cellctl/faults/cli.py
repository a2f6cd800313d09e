"""``cellctl faults``: the fault-injection harness an integrator runs before the cell goes live.

``cellctl faults list`` shows every scenario (name, layer, fault, required safe outcome);
``cellctl faults run NAME…|--all [--json FILE] [--seed N]`` brings up a simulated cell behind a
zenoh interposer (and a production-configured one for the bus-security scenarios), runs them
and prints a pass/fail table; the exit code is 1 when any scenario failed. The harness's
imports stay inside the verbs: ``cellctl`` imports this module to register them.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any


def register(app: Any) -> None:
    import typer

    faults = typer.Typer(help="Fault-injection scenarios: run them before the cell goes live.",
                         no_args_is_help=True)
    app.add_typer(faults, name="faults")

    @faults.command("list")
    def list_(as_json: bool = typer.Option(False, "--json", help="as JSON"),
              markdown: bool = typer.Option(False, "--markdown", help="as the README's "
                                            "table")) -> None:
        """Every scenario: name, layer, fault, required safe outcome."""
        from cellctl.faults.harness import catalog_markdown, select

        scenarios = select(run_all=True)
        if markdown:
            typer.echo(catalog_markdown(scenarios), nl=False)
            return
        if as_json:
            typer.echo(json.dumps([{"name": s.name, "layer": s.layer, "fault": s.fault,
                                    "outcome": s.outcome} for s in scenarios], indent=2))
            return
        for s in scenarios:
            typer.echo(f"{s.name}  [{s.layer}]\n    fault:   {s.fault}\n"
                       f"    outcome: {s.outcome}")
        typer.echo(f"{len(scenarios)} scenarios")

    @faults.command("run")
    def run(
        names: list[str] = typer.Argument(None, help="scenario names (see `cellctl faults "
                                                     "list`)"),
        run_all: bool = typer.Option(False, "--all", help="every scenario"),
        json_out: Path | None = typer.Option(None, "--json", help="write the verdicts, every "
                                             "check with its evidence, to this file"),
        seed: int = typer.Option(0, "--seed", help="world and interposer seed"),
        rate: float = typer.Option(5.0, "--rate", help="sim time / wall time on the driver "
                                   "side"),
        model: Path | None = typer.Option(None, "--model", help="a trained model directory "
                                          "(default: the sim teacher's, trained at first use)"),
        data_dir: Path = typer.Option(Path("runs"), "--data-dir", help="where the default "
                                      "model is cached"),
        workdir: Path | None = typer.Option(None, "--workdir", help="keep configs, logs and "
                                            "recordings here (default: a temporary directory)"),
    ) -> None:
        """Run scenarios; print a pass/fail table (exit 1 if any failed)."""
        import asyncio

        from cellctl.core import log
        from cellctl.core.errors import ConfigError
        from cellctl.faults.harness import ensure_model, select, table, to_json

        # the in-process beds' warnings go with the progress, to stderr: stdout is the table
        log.configure("warning", stream=sys.stderr)
        if not names and not run_all:
            raise ConfigError("name scenarios to run, or --all (`cellctl faults list`)",
                              field="scenario")
        scenarios = select(names or [], run_all)
        if not rate > 0:
            raise ConfigError("--rate must be > 0", field="rate")
        model_dir = model or ensure_model(data_dir, seed, echo=lambda m: typer.echo(m, err=True))

        def progress(done: int, total: int, s: Any, res: Any) -> None:
            if res is None:
                typer.echo(f"[{done + 1}/{total}] {s.name} …", err=True)
            else:
                mark = "PASS" if res.passed else "FAIL"
                why = f"  {res.first_failure()[:110]}" if not res.passed else ""
                typer.echo(f"      {mark} in {res.seconds:.1f} s{why}", err=True)

        from cellctl.faults.harness import run as run_scenarios

        t0 = time.monotonic()
        results = asyncio.run(run_scenarios(scenarios, model=model_dir, workdir=workdir,
                                            rate=rate, seed=seed, progress=progress))
        typer.echo(table(results))
        typer.echo(f"wall time {time.monotonic() - t0:.0f} s")
        if json_out is not None:
            json_out.write_text(to_json(results, {"seed": seed, "rate": rate,
                                                  "model": str(model_dir)}))
            typer.echo(f"verdicts: {json_out}")
        if not all(r.passed for r in results):
            sys.exit(1)


__all__ = ["register"]
