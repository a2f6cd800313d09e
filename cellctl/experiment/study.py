"""``cellctl experiment paper``: the paper's study (§VI) re-run on the simulated cell.

1. **Teaching** — ``n_demos`` direct demonstrations (``cellctl.teach.direct``: the sim
   teacher's intended grasp on each rendered scene of the 20-head teaching batch, the state
   through the cell's scene skill, jitter and a labelled share of inconsistent ones; not
   teleoperated) at random poses; Algorithm 1 trains with the paper's augmentation three ways:
   our residual filter, eq. 3 as published, and no filter ("including inconsistent").
2. **Table I** — R² ± std per action group of each policy on fresh scenes of the unseen test
   batch, scored against the teacher's *intent* (its noise-free plan, never a jittered or
   inconsistent one), and each filter's precision/recall against the planted labels.
3. **Fig. 7** — the unseen heads × poses through the full supervisor (``trials``): success
   per head, overall, bruised, failures by cause; beside it, on the same heads and poses, the
   no-learning baselines and the teacher's own grasps (``baselines``).
4. **Sweeps** the paper did not run — Table I and success against the share of inconsistent
   demonstrations and against the number of demonstrations, per filter.

Everything is seeded from :class:`StudyConfig`; the report names the seeds and the config.
"""

from __future__ import annotations

import asyncio
import json
import platform
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cellctl.core.clock import FakeClock
from cellctl.core.errors import ConfigError
from cellctl.experiment.baselines import (
    CentroidRule,
    ConstantThreshold,
    TeacherOracle,
    median_threshold,
)
from cellctl.experiment.trials import Schedule, Trial, run_trials, tally, trials_json
from cellctl.settings import LayoutSettings
from cellctl.skills.scene import Scene
from cellctl.teach.direct import direct_demos
from drivers.sim.teacher import SimTeacher
from drivers.sim.world import World
from policies.consistency import FilterOptions, precision_recall
from policies.dataset import Demonstrations
from policies.features import FeatureError
from policies.representation import canonical_actions, canonical_states
from policies.train import TrainOptions, r2_table

Array = NDArray[np.float64]
Echo = Callable[[str], None]
#: the three ways Algorithm 1 is trained: our residual filter, eq. 3 as published, none
FILTERS = ("residual", "eq3", "none")
#: the sweeps' constant-threshold baseline row (its "filter" key: no filter is trained for it)
CONSTANT_ROW = "baseline: constant threshold"
#: the Fig. 7 rows: key → the name the report gives it
FIG7 = {"residual": "learned (residual filter)", "eq3": "learned (eq. 3)",
        "none": "learned (no filter)", "constant": "baseline: constant threshold",
        "centroid": "baseline: centroid rule", "teacher": "reference: teacher's intent"}


@dataclass
class StudyConfig:
    # demonstrations on the teaching batch (paper: 525)
    n_demos: int = 525
    # share of inconsistent demonstrations the teacher gives (paper: 28 of 525)
    inconsistent: float = 28 / 525
    # unseen test heads × random poses each through the supervisor (paper Fig. 7: 14 × 5)
    test_heads: int = 14
    poses: int = 5
    # fresh test-batch scenes on which Table I is scored against the teacher's intent
    eval_scenes: int = 150
    # seed of the world (teaching poses, sensor noise), the teacher and the trial schedule
    seed: int = 0
    # sim time / wall time of the embedded cell (the sim waits for the hand bridge anyway)
    rate: float = 5.0
    # sweeps: shares of inconsistent demonstrations, and numbers of demonstrations
    sweep_contamination: tuple[float, ...] = (0.0, 0.05, 0.1, 0.2, 0.3)
    sweep_demos: tuple[int, ...] = (100, 200, 350, 525)
    # heads × poses each sweep point runs through the supervisor (0 = Table I only)
    sweep_heads: int = 14
    sweep_poses: int = 1
    # the filters trained at every sweep point
    sweep_filters: tuple[str, ...] = FILTERS
    # which policies run the Fig. 7 protocol (keys of FIG7): all by default
    fig7_policies: tuple[str, ...] = ("residual", "eq3", "none", "constant", "centroid",
                                      "teacher")
    # [sim] overrides of the test bed (e.g. {"lettuce": {"mass_visible": 0.3}})
    sim: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.n_demos < 40:
            raise ConfigError("n_demos must be >= 40 (folds and a validation split)",
                              field="n_demos")
        if not 0.0 <= self.inconsistent < 0.5:
            raise ConfigError("inconsistent must be in [0, 0.5)", field="inconsistent")
        for name in ("test_heads", "poses", "eval_scenes"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1", field=name)
        if self.test_heads > 14:
            raise ConfigError("test_heads must be <= 14 (the unseen batch)", field="test_heads")
        if any(not 0.0 <= c < 0.5 for c in self.sweep_contamination):
            raise ConfigError("sweep_contamination shares must be in [0, 0.5)",
                              field="sweep_contamination")
        if any(n < 40 for n in self.sweep_demos):
            raise ConfigError("sweep_demos must all be >= 40", field="sweep_demos")
        bad = [f for f in self.fig7_policies if f not in FIG7]
        if bad:
            raise ConfigError(f"fig7_policies must be among {tuple(FIG7)}, got {bad}",
                              field="fig7_policies")
        bad = [f for f in self.sweep_filters if f not in FILTERS]
        if bad:
            raise ConfigError(f"sweep_filters must be among {FILTERS}, got {bad}",
                              field="sweep_filters")

    @classmethod
    def quick(cls, **kw: Any) -> StudyConfig:
        """A few minutes on 2 cores for CI: same structure, small numbers."""
        base: dict[str, Any] = dict(n_demos=120, test_heads=3, poses=2, eval_scenes=40,
                                    sweep_contamination=(0.0, 0.2), sweep_demos=(60, 120),
                                    sweep_heads=2, sweep_filters=("residual", "none"))
        base.update(kw)
        return cls(**base)


def _options(method: str, seed: int) -> TrainOptions:
    if method == "none":
        return TrainOptions(use_filter=False, seed=seed, compare_inconsistent=False)
    return TrainOptions(filter=FilterOptions(method=method), seed=seed,  # type: ignore[arg-type]
                        compare_inconsistent=False)


@dataclass
class Taught:
    demos: Demonstrations
    labels: list[str]
    lettuces: list[int]
    skipped: dict[str, int]
    seconds: float


def teach(cfg: StudyConfig, n: int, share: float, seed_offset: int = 0) -> Taught:
    """Direct demonstrations on the teaching batch (module doc, step 1)."""
    t0 = time.perf_counter()
    world = World.from_options({**cfg.sim, "seed": cfg.seed + seed_offset}, FakeClock())
    gen = direct_demos(world, SimTeacher(seed=cfg.seed + 1 + seed_offset,
                                         inconsistent_share=share), n)
    return Taught(gen.demos, gen.labels, gen.lettuces, gen.skipped, time.perf_counter() - t0)


def intent_set(cfg: StudyConfig) -> tuple[Array, Array]:
    """(states, intended actions) on fresh scenes of the unseen test batch: the teacher's
    noise-free plan for each (Table I's reference)."""
    world = World.from_options({**cfg.sim, "seed": cfg.seed + 1000}, FakeClock())
    world.use_batch("test")
    scene = Scene(LayoutSettings(), world.camera)
    ref = world.reference().depth
    teacher = SimTeacher()
    states: list[Array] = []
    actions: list[Array] = []
    tries = 0
    while len(states) < cfg.eval_scenes and tries < 3 * cfg.eval_scenes:
        tries += 1
        truth = world.new_scene()
        try:
            st = scene.state(world.capture(color=False).depth, ref).state
        except FeatureError:
            continue
        states.append(np.asarray(st, float))
        actions.append(teacher.intended(truth).action())
    s = canonical_states(np.array(states))[0]
    return s, canonical_actions(s, np.array(actions))


def train_policy(taught: Taught, method: str, out: Path, seed: int) -> tuple[Any, dict[str, Any]]:
    from policies.policy import Policy
    from policies.train import train

    report = train(taught.demos, out, _options(method, seed))
    return Policy.load(out), report


def filter_scores(report: dict[str, Any], labels: list[str]) -> dict[str, Any]:
    rejected = np.zeros(len(labels), bool)
    for r in report.get("rejected", []):
        rejected[int(r)] = True
    bad = np.array([lb != "consistent" for lb in labels], bool)
    p, r = precision_recall(rejected, bad)
    return {"precision": p, "recall": r, "rejected": int(rejected.sum()),
            "planted": int(bad.sum()), "caught": int((rejected & bad).sum()),
            "rejected_rows": [int(i) for i in np.nonzero(rejected)[0]]}


def table_i(policy: Any, states: Array, intended: Array) -> dict[str, Any]:
    return r2_table(intended, np.asarray(policy.predict(states), float))


def _trials(policy: Any, schedule: Schedule, cfg: StudyConfig, echo: Echo, label: str
            ) -> list[Trial]:
    n = len(schedule)
    done = [0]

    def note(t: Trial) -> None:
        done[0] += 1
        if done[0] == n or done[0] % 5 == 0:
            echo(f"  {label}: {done[0]}/{n} cycles ({t.outcome})")

    return asyncio.run(run_trials(policy, schedule, rate=cfg.rate, seed=cfg.seed,
                                  overrides={"sim": dict(cfg.sim)} if cfg.sim else None,
                                  on_trial=note))


def run_study(cfg: StudyConfig, out: Path, echo: Echo = print) -> dict[str, Any]:
    """The whole study (module doc) into ``out``: results.json, config.json, report.md, PNGs."""
    from cellctl.experiment import report as report_mod

    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    res: dict[str, Any] = {"config": asdict(cfg), "started": time.strftime(
        "%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "host": platform.node(),
        "teaching": {}, "table_i": {}, "filters": {}, "fig7": {}, "sweeps": {}}
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n")
    with tempfile.TemporaryDirectory(prefix="cellctl-study-") as tmp_s:
        tmp = Path(tmp_s)
        echo(f"teaching: {cfg.n_demos} direct demonstrations, {cfg.inconsistent:.1%} "
             "inconsistent, on the 20-head teaching batch …")
        taught = teach(cfg, cfg.n_demos, cfg.inconsistent)
        res["teaching"] = {
            "path": "direct (cellctl.teach.direct: the sim teacher's intended grasps on "
                    "rendered scenes, states through cellctl.skills.scene; no teleoperation)",
            "n": len(taught.labels), "labels": taught.labels, "lettuces": taught.lettuces,
            "inconsistent": int(sum(lb != "consistent" for lb in taught.labels)),
            "skipped": taught.skipped, "seconds": round(taught.seconds, 1)}
        echo(f"  {len(taught.labels)} demonstrations "
             f"({res['teaching']['inconsistent']} inconsistent) in {taught.seconds:.0f} s")
        states, intended = intent_set(cfg)
        res["table_i"]["n_scenes"] = len(states)
        policies: dict[str, Any] = {}
        for method in FILTERS:
            echo(f"training ({method}) …")
            t = time.perf_counter()
            pol, rep = train_policy(taught, method, tmp / f"model-{method}", cfg.seed)
            policies[method] = pol
            res["table_i"][method] = table_i(pol, states, intended)
            res["filters"][method] = {**(filter_scores(rep, taught.labels)
                                         if method != "none" else {}),
                                      "n_kept": rep.get("n_kept"),
                                      "train_s": round(time.perf_counter() - t, 1),
                                      "checksum": rep.get("checksum")}
        spt = median_threshold(taught.demos.actions, taught.labels)
        res["baselines"] = {"constant_spt": spt}
        schedule = Schedule.make(cfg.test_heads, cfg.poses, World().cfg.pick_area, cfg.seed)
        res["schedule"] = [asdict(s) for s in schedule.items]
        make: dict[str, Any] = {
            "residual": lambda: policies["residual"],
            "eq3": lambda: policies["eq3"],
            "none": lambda: policies["none"],
            "constant": lambda: ConstantThreshold(policies["residual"], spt),
            "centroid": lambda: CentroidRule(spt),
            "teacher": lambda: (lambda world: TeacherOracle(world)),
        }
        candidates = {FIG7[k]: make[k]() for k in FIG7 if k in cfg.fig7_policies}
        for name, pol in candidates.items():
            echo(f"Fig. 7 protocol, {name}: {len(schedule)} cycles through the supervisor …")
            rows = _trials(pol, schedule, cfg, echo, name)
            res["fig7"][name] = {**tally(rows), "trials": trials_json(rows)}
        res["sweeps"] = sweeps(cfg, tmp, states, intended, echo, spt)
    res["seconds"] = round(time.perf_counter() - t_start, 1)
    (out / "results.json").write_text(json.dumps(res, indent=1, default=_json) + "\n")
    report_mod.write_report(res, out)
    echo(f"report: {out / 'report.md'}")
    return res


def sweeps(cfg: StudyConfig, tmp: Path, states: Array, intended: Array, echo: Echo,
           spt: float | None = None) -> dict[str, Any]:
    """Table I, filter precision/recall and (with sweep_heads) success per point, beside the
    no-learning baselines on the same heads and poses (one seeded schedule for every point):
    the constant-threshold baseline per point (the pose of the point's first filter, one
    threshold: the point's consistent demonstrations' median), and the centroid rule once —
    it learns nothing from the demonstrations, so one run is its line on every point (its
    threshold ``spt``, the main teaching's median, as in Fig. 7)."""
    sched = (Schedule.make(cfg.sweep_heads, cfg.sweep_poses, World().cfg.pick_area,
                           cfg.seed + 7) if cfg.sweep_heads > 0 else None)
    out: dict[str, Any] = {"contamination": [], "demos": [], "centroid": None}
    points = ([("contamination", c, cfg.n_demos) for c in cfg.sweep_contamination]
              + [("demos", cfg.inconsistent, n) for n in cfg.sweep_demos])
    if sched is not None and points:
        c_spt = spt if spt is not None else 50.0
        echo(f"sweep baseline: centroid rule (threshold {c_spt:.1f}), once for every point …")
        t = tally(_trials(CentroidRule(c_spt), sched, cfg, echo, "sweep centroid rule"))
        out["centroid"] = {"spt": c_spt, **_success(t)}
    for i, (kind, share, n) in enumerate(points):
        taught = teach(cfg, n, share, seed_offset=10 + i)
        planted = int(sum(lb != "consistent" for lb in taught.labels))
        first: Any = None
        for method in cfg.sweep_filters:
            echo(f"sweep {kind}: {n} demonstrations, {share:.0%} inconsistent, {method} …")
            pol, rep = train_policy(taught, method, tmp / f"sweep-{i}-{method}", cfg.seed)
            first = pol if first is None else first
            tab = table_i(pol, states, intended)
            row: dict[str, Any] = {
                "share": share, "n_demos": n, "filter": method, "planted": planted,
                "r2": {g: v["r2_mean"] for g, v in tab["groups"].items()},
                "r2_overall": tab["overall"]["r2_mean"],
                "orientation_error_deg": tab["orientation_error_deg"]["median"],
                "position_error_mm": tab["position_error_mm"]["median"]}
            if method != "none":
                row.update({k: v for k, v in filter_scores(rep, taught.labels).items()})
            if sched is not None:
                rows = _trials(pol, sched, cfg, echo, f"{kind} {share:.0%}/{n} {method}")
                t = tally(rows)
                row.update(_success(t))
            out[kind].append(row)
        if sched is not None and first is not None:
            p_spt = median_threshold(taught.demos.actions, taught.labels)
            base = ConstantThreshold(first, p_spt)
            rows = _trials(base, sched, cfg, echo, f"{kind} {share:.0%}/{n} constant")
            t = tally(rows)
            out[kind].append({
                "share": share, "n_demos": n, "filter": CONSTANT_ROW, "planted": planted,
                "pose_of": cfg.sweep_filters[0], "spt": p_spt,
                **_success(t)})
    return out


def _success(t: dict[str, Any]) -> dict[str, Any]:
    """A sweep row's success fields from a ``tally``."""
    return {"success_rate": t["success_rate"], "successes": t["successes"],
            "n_trials": t["n"], "bruised": t["bruised"],
            "peak_pressure_max": t["peak_pressure_max"], "bruised_peaks": t["bruised_peaks"]}


def _json(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


def quick_config(**kw: Any) -> StudyConfig:
    return StudyConfig.quick(**kw)


__all__ = ["CONSTANT_ROW", "FILTERS", "StudyConfig", "intent_set", "quick_config", "run_study",
           "table_i", "teach"]
