"""The study's report: ``report.md`` and PNG plots from ``results.json``'s numbers only (a
test recomputes figures of the report from the raw trials to prove it)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from cellctl.core.errors import ConfigError
from cellctl.experiment.trials import CAUSES

GROUPS = ("position", "orientation", "gripper", "pressure")
LEARNED = "learned (residual filter)"
INSTALL = "pip install 'cellctl[experiment]'  (or: .venv/bin/pip install matplotlib)"


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:
        raise ConfigError(f"the study's plots need matplotlib: {INSTALL}",
                          field="matplotlib") from err
    return plt


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.0f} %"


def _r2(v: dict[str, Any] | None) -> str:
    if not v or v.get("r2_mean") is None:
        return "—"
    return f"{v['r2_mean']:.3f} ± {v['r2_std']:.3f}"


def fig7_lines(res: dict[str, Any]) -> list[str]:
    lines = ["| policy | success | bruised (any) | " + " | ".join(c for c in CAUSES[1:]) + " |",
             "| --- | --- | --- | " + " | ".join("---" for _ in CAUSES[1:]) + " |"]
    for name, t in res["fig7"].items():
        lines.append(f"| {name} | {t['successes']}/{t['n']} ({_pct(t['success_rate'])}) | "
                     f"{t['bruised']} | " + " | ".join(str(t["causes"][c]) for c in CAUSES[1:])
                     + " |")
    return lines


def _peak_cell(value: Any, t: Any, phase: Any, finger: Any, sensor: Any) -> str:
    if value is None or t is None or finger is None or int(finger) < 0:
        return "—"
    return (f"{float(value):.0f} at {float(t):.2f} s, {phase or '?'}, "
            f"finger {int(finger) + 1} sensor {int(sensor) + 1}")


def _guard_cell(r: dict[str, Any]) -> str:
    # rows written before the grip guard's count was kept have neither field
    if "hold_reliefs" not in r:
        return "—"
    return f"{int(r['hold_reliefs'])}, {float(r.get('hold_peak', 0.0)):.0f}"


def peak_lines(res: dict[str, Any]) -> list[str]:
    """One row per bruised cycle of Fig. 7: where its highest true pressure and the highest
    reading the cell saw were (results.json's trial rows: peak_*, reading_*)."""
    lines = ["| policy | cycle | head | limit | highest true pressure (counts, s from the cycle's "
             "start, supervisor state, sensor) | head then | closing | highest reading the hand "
             "reported | grip guard: eases, highest reading it saw |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    n = 0
    for name, t in res["fig7"].items():
        for r in t.get("trials", []):
            if not r.get("bruised"):
                continue
            n += 1
            true = _peak_cell(r.get("peak_pressure"), r.get("peak_t"), r.get("peak_phase"),
                              r.get("peak_finger"), r.get("peak_sensor"))
            seen = _peak_cell(r.get("reading_peak"), r.get("reading_t"),
                              r.get("reading_phase"), r.get("reading_finger"),
                              r.get("reading_sensor"))
            lines.append(f"| {name} | {r['cycle']} | {r['lettuce']} | "
                         f"{float(r['damage_limit']):.0f} | {true} | "
                         f"{r.get('peak_world_state') or '—'} | "
                         f"{'yes' if r.get('peak_closing') else 'no'} | {seen} | "
                         f"{_guard_cell(r)} |")
    return lines if n else ["No cycle bruised a head."]


def table_i_lines(res: dict[str, Any]) -> list[str]:
    tab = res["table_i"]
    lines = ["| trained on | " + " | ".join(GROUPS) + " | Table I row (pos+orient+spt) | "
             "orientation error median | position error median |",
             "| --- | " + " | ".join("---" for _ in GROUPS) + " | --- | --- | --- |"]
    names = {"residual": "consistent only (our residual filter)",
             "eq3": "consistent only (eq. 3 as published)",
             "none": "including inconsistent (no filter)"}
    for key, label in names.items():
        if key not in tab:
            continue
        t = tab[key]
        lines.append(f"| {label} | " + " | ".join(_r2(t["groups"].get(g)) for g in GROUPS)
                     + f" | {_r2(t['overall'])} | {t['orientation_error_deg']['median']:.1f}° "
                     f"| {t['position_error_mm']['median']:.1f} mm |")
    return lines


def filter_lines(res: dict[str, Any]) -> list[str]:
    lines = ["| filter | planted | rejected | caught | precision | recall |",
             "| --- | --- | --- | --- | --- | --- |"]
    for key in ("residual", "eq3"):
        f = res["filters"].get(key, {})
        if "precision" in f:
            lines.append(f"| {key} | {f['planted']} | {f['rejected']} | {f['caught']} | "
                         f"{f['precision']:.2f} | {f['recall']:.2f} |")
    return lines


def sweep_lines(rows: list[dict[str, Any]], kind: str,
                centroid: dict[str, Any] | None = None) -> list[str]:
    """One row per point and filter, the constant-threshold baseline's row after each point's
    filters, and the centroid rule's one run (the same on every point) as the last row."""
    head = "share inconsistent" if kind == "contamination" else "demonstrations"
    lines = [f"| {head} | filter | R² position | R² orientation | R² pressure | precision | "
             "recall | success (supervisor) |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]

    def succ(r: dict[str, Any]) -> str:
        if "success_rate" not in r:
            return "—"
        return (f"{r['successes']}/{r['n_trials']} ({_pct(r['success_rate'])}), "
                f"{r['bruised']} bruised")

    for r in rows:
        x = f"{r['share']:.0%} ({r['planted']})" if kind == "contamination" else str(r["n_demos"])
        caught = "precision" in r and r["planted"] > 0  # nothing planted: nothing to score
        p = f"{r['precision']:.2f}" if caught else "—"
        rc = f"{r['recall']:.2f}" if caught else "—"
        name = r["filter"]
        if "spt" in r and "pose_of" in r:
            name = f"{name} ({r['pose_of']}'s pose, {r['spt']:.1f})"

        def g(key: str, row: dict[str, Any] = r) -> str:
            v = row.get("r2", {}).get(key)
            return "—" if v is None else f"{v:.3f}"
        lines.append(f"| {x} | {name} | {g('position')} | {g('orientation')} | "
                     f"{g('pressure')} | {p} | {rc} | {succ(r)} |")
    if centroid is not None and rows:
        lines.append(f"| every point | baseline: centroid rule ({centroid['spt']:.1f}; learns "
                     f"nothing, run once) | — | — | — | — | — | {succ(centroid)} |")
    return lines


def plots(res: dict[str, Any], out: Path) -> list[str]:
    plt = _pyplot()
    files: list[str] = []
    fig7 = res["fig7"]
    names = [n for n in fig7 if fig7[n]["n"]]
    if names:
        heads = sorted({int(h) for n in names for h in fig7[n]["per_head"]})
        fig, ax = plt.subplots(figsize=(10, 4))
        w = 0.8 / len(names)
        for i, n in enumerate(names):
            ph = fig7[n]["per_head"]
            ys = [100 * ph[str(h)]["successes"] / ph[str(h)]["n"] if str(h) in ph else 0.0
                  for h in heads]
            ax.bar([h + (i - (len(names) - 1) / 2) * w for h in heads], ys, w, label=n)
        ax.set_xticks(heads)
        ax.set_xticklabels([str(h + 1) for h in heads])
        ax.set_xlabel("unseen lettuce")
        ax.set_ylabel("success (%)")
        ax.set_ylim(0, 105)
        ax.set_title("Fig. 7: success per unseen lettuce through the supervisor")
        ax.legend(fontsize=7, loc="lower left")
        fig.tight_layout()
        fig.savefig(out / "fig7_per_lettuce.png", dpi=110)
        plt.close(fig)
        files.append("fig7_per_lettuce.png")
    for kind, xkey, xlabel in (("contamination", "share", "share of inconsistent demonstrations"),
                               ("demos", "n_demos", "number of demonstrations")):
        rows = res["sweeps"].get(kind, [])
        if not rows:
            continue
        has_success = any("success_rate" in r for r in rows)
        fig, axes = plt.subplots(1, 3 if has_success else 2, figsize=(13 if has_success else 9,
                                                                     3.6))
        for method in sorted({r["filter"] for r in rows}):
            rr = sorted((r for r in rows if r["filter"] == method), key=lambda r: r[xkey])
            xs = [r[xkey] for r in rr]
            if "r2" in rr[0]:  # a trained policy (the baseline rows have no Table I)
                axes[0].plot(xs, [r["r2"].get("pressure") for r in rr], "o-",
                             label=f"{method}: pressure")
                axes[0].plot(xs, [r["r2"].get("orientation") for r in rr], "s--",
                             label=f"{method}: orientation")
            if method != "none" and "r2" in rr[0]:
                # nothing planted: nothing to score (a gap, not a 0)
                axes[1].plot(xs, [r.get("precision") if r["planted"] else None for r in rr],
                             "o-", label=f"{method}: precision")
                axes[1].plot(xs, [r.get("recall") if r["planted"] else None for r in rr], "s--",
                             label=f"{method}: recall")
            if has_success:
                axes[2].plot(xs, [100 * r.get("success_rate", 0.0) for r in rr],
                             "o-" if "r2" in rr[0] else "D:", label=method)
        centroid = res["sweeps"].get("centroid")
        if has_success and centroid is not None:
            axes[2].axhline(100 * centroid["success_rate"], color="k", ls="--", lw=1,
                            label="baseline: centroid rule (once)")
        axes[0].set_ylabel("R² vs the teacher's intent")
        axes[1].set_ylabel("filter precision / recall")
        if has_success:
            axes[2].set_ylabel("success through the supervisor (%)")
        for ax in axes:
            ax.set_xlabel(xlabel)
            ax.legend(fontsize=7)
        fig.tight_layout()
        name = f"sweep_{kind}.png"
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        files.append(name)
    return files


def verdict_lines(res: dict[str, Any]) -> list[str]:
    fig7 = res["fig7"]
    lines: list[str] = []
    learned = fig7.get(LEARNED)
    base = {n: t for n, t in fig7.items() if n.startswith("baseline")}
    best_name = max(base, key=lambda n: base[n]["success_rate"]) if base else None
    if learned is not None:
        lines.append(f"- Learned policy (residual filter) through the full supervisor: "
                     f"{learned['successes']}/{learned['n']} ({_pct(learned['success_rate'])}), "
                     f"{learned['bruised']} bruised (target ≥ 90 %, 0 bruised).")
    if learned is not None and best_name is not None:
        gap = 100 * (learned["success_rate"] - base[best_name]["success_rate"])
        lines.append(f"- Best no-learning baseline: {best_name}, "
                     f"{_pct(base[best_name]['success_rate'])}; the learned policy is "
                     f"{gap:+.0f} points from it (target ≥ +15)."
                     + ("" if gap >= 15 else " **Learning does not beat the baselines by the "
                        "target margin on this test bed.**"))
    sw = res.get("sweeps", {})
    gaps: list[str] = []
    for kind in ("contamination", "demos"):
        pts: dict[tuple[float, int], dict[str, float]] = {}
        for r in sw.get(kind, []):
            if "success_rate" in r:
                pts.setdefault((r["share"], r["n_demos"]), {})[r["filter"]] = r["success_rate"]
        for (share, n), by in pts.items():
            if "residual" not in by:
                continue
            best = max([v for k, v in by.items() if k.startswith("baseline")]
                       + ([sw["centroid"]["success_rate"]] if sw.get("centroid") else []),
                       default=None)
            if best is not None:
                where = f"{share:.0%}" if kind == "contamination" else f"{n} demos"
                gaps.append(f"{where} {100 * (by['residual'] - best):+.0f}")
    if gaps:
        lines.append("- Sweeps through the supervisor, learned (residual filter) minus the best "
                     "no-learning baseline on the same heads and poses, in points: "
                     + ", ".join(gaps) + ".")
    tab = res["table_i"]
    if "residual" in tab and "none" in tab:
        ahead = [g for g in GROUPS if (tab["residual"]["groups"][g]["r2_mean"] or -9)
                 > (tab["none"]["groups"][g]["r2_mean"] or -9)]
        lines.append(f"- Filtered ahead of including-inconsistent against the teacher's intent "
                     f"on {len(ahead)} of {len(GROUPS)} groups ({', '.join(ahead) or 'none'}).")
    return lines


def write_report(res: dict[str, Any], out: Path) -> Path:
    files = plots(res, out)
    cfg = res["config"]
    t = res["teaching"]
    md = [
        "# The paper's study on the simulated cell",
        "",
        f"Run {res['started']} on {res['host']} in {res['seconds']:.0f} s. Exact config: "
        "`config.json`; every number below is in `results.json` (trials one row per cycle).",
        "",
        "## Verdict", "", *verdict_lines(res), "",
        "## Teaching (§VI)", "",
        f"{t['n']} demonstrations, {t['inconsistent']} of them inconsistent "
        f"(asked: {cfg['inconsistent']:.1%}), on the 20-head teaching batch at random poses, "
        f"seed {cfg['seed']}; path: {t['path']}. Training: Algorithm 1 with the paper's "
        "augmentation, three ways (our residual filter, eq. 3 as published, no filter).",
        "",
        "## Table I — R² ± std per group against the teacher's intent", "",
        f"On {res['table_i']['n_scenes']} fresh scenes of the unseen test batch; the reference is "
        "the teacher's noise-free intended grasp (never a jittered or inconsistent one).", "",
        *table_i_lines(res), "",
        "Consistency filter against the planted labels:", "", *filter_lines(res), "",
        "## Fig. 7 — unseen lettuces × poses through the full supervisor", "",
        f"{cfg['test_heads']} unseen heads × {cfg['poses']} random poses (the same for every "
        "row), capture → predict → approach → close until threshold → lift → place → verify "
        f"on the embedded cell at {cfg['rate']:g}× sim time. Baselines: constant threshold = "
        "the learned pose with one threshold "
        f"({res['baselines']['constant_spt']:.1f} counts, the consistent demonstrations' "
        "median) for every head; centroid rule = no learning at all (cellctl/experiment/"
        "baselines.py); teacher's intent = the grasp the teacher means, from the world's truth.",
        "", *fig7_lines(res), "",
        "Causes (paper §VI): wrong_end = grasp on the leaf side; orientation = closing axis "
        "> 30° off across; position = off the spine by more than the half-width; slip = too "
        "light a grip (at lift-off or in the carry); missed = never lifted; fault = a device or "
        "state timeout; dropped = let go away from the place point.", "",
        "![Fig. 7](fig7_per_lettuce.png)" if "fig7_per_lettuce.png" in files else "", "",
        "### Where each bruised cycle peaked", "",
        "A bruise is a sensor over the head's limit or pressure held over 0.85 of it (dose); "
        "the true pressure is the world's, before noise and the sensors' 127-count clip.", "",
        *peak_lines(res), "",
        "## Sweeps", "",
        "### Share of inconsistent demonstrations", "",
        *sweep_lines(res["sweeps"].get("contamination", []), "contamination",
                     res["sweeps"].get("centroid")), "",
        "![contamination](sweep_contamination.png)" if "sweep_contamination.png" in files
        else "", "",
        "### Number of demonstrations", "",
        *sweep_lines(res["sweeps"].get("demos", []), "demos", res["sweeps"].get("centroid")),
        "",
        "![demos](sweep_demos.png)" if "sweep_demos.png" in files else "", "",
    ]
    path = out / "report.md"
    path.write_text("\n".join(md) + "\n")
    return path


__all__ = ["INSTALL", "peak_lines", "write_report"]
