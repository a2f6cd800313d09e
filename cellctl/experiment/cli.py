"""``cellctl experiment paper [--quick] --out DIR``: the paper's study on the simulated cell
(cellctl/experiment/study.py). Imported by the CLI only when the verb runs (scikit-learn,
matplotlib)."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def register(app: Any) -> None:
    import typer

    exp = typer.Typer(help="Studies on the simulated cell (the paper's, with baselines).",
                      no_args_is_help=True)
    app.add_typer(exp, name="experiment")

    @exp.command("paper")
    def paper(
        out: Path = typer.Option(..., "--out", help="directory for report.md, results.json, "
                                 "config.json and the PNG plots"),
        quick: bool = typer.Option(False, "--quick", help="small numbers, a few minutes (CI)"),
        demos: int | None = typer.Option(None, "--demos", help="demonstrations (default 525; "
                                         "quick 120)"),
        inconsistent: float | None = typer.Option(None, "--inconsistent", help="share of "
                                                  "inconsistent demonstrations (default 28/525)"),
        poses: int | None = typer.Option(None, "--poses", help="poses per unseen head (5)"),
        heads: int | None = typer.Option(None, "--heads", help="unseen heads (14)"),
        seed: int = typer.Option(0, "--seed", help="world, teacher and schedule seed"),
        rate: float = typer.Option(5.0, "--rate", help="sim time / wall time of the cell"),
        no_sweeps: bool = typer.Option(False, "--no-sweeps", help="skip the sweeps"),
        fig7: str | None = typer.Option(None, "--fig7", help="comma-separated Fig. 7 rows "
                                        "(residual, eq3, none, constant, centroid, teacher; "
                                        "default all)"),
    ) -> None:
        """Re-run the paper's study (§VI: teaching, Table I, Fig. 7) with sweeps and the
        no-learning baselines; writes DIR/report.md."""
        from cellctl.core import log
        from cellctl.experiment.report import _pyplot
        from cellctl.experiment.study import StudyConfig, run_study

        _pyplot()  # say how to install matplotlib before an hour of work, not after
        log.configure(level="error")
        kw: dict[str, Any] = {"seed": seed, "rate": rate}
        for name, v in (("n_demos", demos), ("inconsistent", inconsistent), ("poses", poses),
                        ("test_heads", heads)):
            if v is not None:
                kw[name] = v
        if fig7:
            kw["fig7_policies"] = tuple(x.strip() for x in fig7.split(",") if x.strip())
        if no_sweeps:
            kw.update(sweep_contamination=(), sweep_demos=())
        cfg = StudyConfig.quick(**kw) if quick else StudyConfig(**kw)

        def echo(msg: str) -> None:
            typer.echo(msg, err=True)

        run_study(cfg, out, echo)
        typer.echo(str(out / "report.md"))
