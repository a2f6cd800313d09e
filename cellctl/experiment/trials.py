"""Grasp trials through the full supervisor on the simulated cell (paper Fig. 7 protocol).

A :class:`Schedule` fixes the heads and their poses (lettuce index of the unseen test batch,
x, y, yaw), so every policy — learned, baselines, the teacher's own — is scored on exactly the
same scenes. :func:`run_trials` runs them through ``cellctl run``'s embedded cell: the sim world,
the three driver nodes and the hand bridge on loopback zenoh, the supervisor's state machine
(capture → predict → approach → close until threshold → lift → place → verify), one scheduled
head placed before each cycle. Each cycle gives one :class:`Trial` row: the supervisor's verdict,
the world's truth (placed, bruised, slipped), the grasp it executed relative to the head, and a
failure cause in the paper's §VI terms (:func:`failure_cause`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from cellctl.core.aio import wait_for
from cellctl.core.bus import BusConfig, open_session
from cellctl.core.errors import CellError
from drivers.sim.lettuce import LettucePose
from drivers.sim.truth import Truth

#: failure causes, in the order the report lists them (paper §VI: orientation, bad grip/slip)
CAUSES = ("success", "bruised", "wrong_end", "orientation", "position", "slip", "missed",
          "fault", "dropped")


@dataclass(frozen=True)
class Scheduled:
    lettuce: int  # index in the world's test batch
    x: float  # mm, centre of the footprint
    y: float
    yaw: float  # rad, root direction

    def pose(self) -> LettucePose:
        return LettucePose(self.x, self.y, self.yaw, 0.0)


@dataclass(frozen=True)
class Schedule:
    """Heads × poses; the same for every policy (seeded)."""

    items: tuple[Scheduled, ...]
    seed: int

    @classmethod
    def make(cls, n_heads: int, poses: int, pick_area: tuple[float, float, float, float],
             seed: int, margin: float = 40.0) -> Schedule:
        """``poses`` random poses for each of the first ``n_heads`` test heads, inside the
        pick area less ``margin`` mm (the centre; a long head may overhang, as on a line)."""
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0xF167]))
        x0, x1, y0, y1 = pick_area
        items = [Scheduled(h, float(rng.uniform(x0 + margin, x1 - margin)),
                           float(rng.uniform(y0 + margin, y1 - margin)),
                           float(rng.uniform(-np.pi, np.pi)))
                 for h in range(n_heads) for _ in range(poses)]
        return cls(tuple(items), seed)

    def __len__(self) -> int:
        return len(self.items)


@dataclass
class Trial:
    """One cycle's outcome beside the world's truth."""

    cycle: int
    lettuce: int
    verdict: str  # the supervisor's outcome (success | failed | empty | fault ...)
    outcome: str  # the world's truth: success | bruised | slipped | on_table | dropped ...
    cause: str  # one of CAUSES
    bruised: bool
    peak_pressure: float  # highest true per-sensor pressure in the cycle, counts
    damage_limit: float  # the head's bruise limit, counts
    mass: float  # kg
    close_reason: str = ""
    fault: str = ""
    grasp_u: float = float("nan")  # mm along the head toward the root from its centre
    grasp_v: float = float("nan")  # mm across
    axis_error_deg: float = float("nan")  # closing axis vs across the major axis
    spt: list[float] = field(default_factory=list)  # thresholds the policy gave
    intended_spt: float = float("nan")  # the teacher's threshold for this head
    # where the cycle's highest TRUE pressure (peak_pressure) was: s from the cycle's start
    # (the head placed), the supervisor's state then, the head's (on_table, held ...), the
    # sensor (finger 0/1 = the pair, 2 = the thumb; sensor 0–4 proximal, 5–8 distal), and
    # whether a finger was closing
    peak_t: float = float("nan")
    peak_phase: str = ""
    peak_world_state: str = ""
    peak_finger: int = -1
    peak_sensor: int = -1
    peak_closing: bool = False
    # the same for the highest raw reading the hand reported (clipped at 127): what the cell
    # could see of it
    reading_peak: float = float("nan")
    reading_t: float = float("nan")
    reading_phase: str = ""
    reading_finger: int = -1
    reading_sensor: int = -1
    # the grip guard (from the close's end to the release): how often it eased the fingers,
    # and the highest raw reading it saw
    hold_reliefs: int = 0
    hold_peak: float = 0.0

    @property
    def success(self) -> bool:
        return self.outcome == "success"


def failure_cause(outcome: str, verdict: str, grasp_u: float, grasp_v: float,
                  axis_error_deg: float, half_width: float) -> str:
    """The paper's §VI causes: a grasp on the leaf side (``wrong_end``), the closing axis off
    by more than 30° (``orientation``), off the spine by more than the head's half-width
    (``position``), else a slip from too light a grip (``slip``); ``bruised``; ``missed`` (the
    head never left the table and never slipped); ``fault``; ``dropped`` (let go elsewhere)."""
    if outcome == "success":
        return "success"
    if outcome == "bruised":
        return "bruised"
    if verdict == "fault":
        return "fault"
    if outcome == "dropped":
        return "dropped"
    if outcome == "slipped" or outcome == "on_table":
        if np.isfinite(grasp_u) and grasp_u < 0.0:
            return "wrong_end"
        if np.isfinite(axis_error_deg) and axis_error_deg > 30.0:
            return "orientation"
        if np.isfinite(grasp_v) and abs(grasp_v) > half_width:
            return "position"
        return "slip" if outcome == "slipped" else "missed"
    return outcome


def phase_at(timeline: list[tuple[float, str]], t: float) -> str:
    """The supervisor's state at ``t``: the target of the last transition at or before it
    (``timeline`` in time order, its first entry the state when the cycle began)."""
    state = ""
    for at, target in timeline:
        if at > t:
            break
        state = target
    return state


def peak_fields(truth: Truth, timeline: list[tuple[float, str]]) -> dict[str, Any]:
    """Trial fields of the scene's true and reported peaks (``Truth.peak``,
    ``Truth.reading_peak``), times from the scene's start, phases from ``timeline``."""
    out: dict[str, Any] = {}
    pk, rd, t0 = truth.peak, truth.reading_peak, truth.started
    if pk is not None:
        out.update(peak_t=pk.t - t0, peak_phase=phase_at(timeline, pk.t),
                   peak_world_state=pk.world_state, peak_finger=pk.finger,
                   peak_sensor=pk.sensor, peak_closing=pk.closing)
    if rd is not None:
        out.update(reading_peak=rd.value, reading_t=rd.t - t0,
                   reading_phase=phase_at(timeline, rd.t), reading_finger=rd.finger,
                   reading_sensor=rd.sensor)
    return out


class _Recording:
    """Wraps a policy and keeps the last grasp it gave (the supervisor does not return it)."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.checksum = str(policy.checksum)
        self.last: Any = None

    def act(self, state: Any, ceiling: float) -> Any:
        self.last = self.policy.act(state, ceiling)
        return self.last

    def state_score(self, state: Any) -> Any:
        return self.policy.state_score(state)


def grasp_relative(world: Any, truth: Any, action: Any) -> tuple[float, float, float]:
    """(u, v, axis error °) of a grasp relative to the head as it lay before the cycle."""
    if action is None:
        return float("nan"), float("nan"), float("nan")
    c, s = np.cos(truth.theta), np.sin(truth.theta)
    d = np.asarray(action.position, float)[:2] - np.asarray(truth.centre, float)[:2]
    u, v = float(c * d[0] + s * d[1]), float(-s * d[0] + c * d[1])
    d2 = np.asarray(action.rotation, float)[:, 0]
    across = np.array([-s, c, 0.0])
    cosang = abs(float(d2 @ across)) / max(float(np.linalg.norm(d2[:2])), 1e-9)
    return u, v, float(np.degrees(np.arccos(np.clip(cosang, 0.0, 1.0))))


async def run_trials(policy: Any, schedule: Schedule, *, rate: float = 5.0, seed: int = 0,
                     overrides: dict[str, Any] | None = None, data_dir: Any = None,
                     world_hook: Callable[[Any], None] | None = None,
                     on_trial: Callable[[Trial], None] | None = None) -> list[Trial]:
    """Run ``schedule`` through the embedded cell with ``policy`` (module doc). ``policy`` may
    be a callable ``world → policy`` for one that needs the world (the teacher's)."""
    import tempfile
    from pathlib import Path

    from cellctl.run import EmbeddedOptions, embedded_config
    from cellctl.supervisor import build
    from drivers.simcell import sim_cell

    tmp = None
    if data_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="cellctl-trials-")
        data_dir = tmp.name
    opts = EmbeddedOptions(cycles=max(1, len(schedule)), rate=rate, seed=seed,
                           data_dir=Path(data_dir), overrides=dict(overrides or {}))
    cfg = embedded_config(opts)
    rows: list[Trial] = []
    try:
        async with sim_cell(cfg, rate=rate, seed=seed) as cell:
            world = cell.world
            if world_hook is not None:
                world_hook(world)
            world.use_batch("test")
            first = schedule.items[0]
            world.new_scene(first.lettuce, pose=first.pose())
            pol = _Recording(policy if hasattr(policy, "act") else policy(world))
            before: dict[str, Any] = {}
            # (world time, supervisor state) of this cycle's transitions, for the peaks' phase
            timeline: list[tuple[float, str]] = []
            with open_session(BusConfig(connect=list(cell.bus.listen))) as session:
                sup = build(cfg, session, pol, clock=cell.clock)
                sup.machine.max_consecutive_failures = len(schedule) + 1  # measure, do not stop

                async def place(n: int) -> None:
                    item = schedule.items[len(rows) % len(schedule)]
                    world.new_scene(item.lettuce, pose=item.pose())
                    pol.last = None
                    before["truth"] = world.truth
                    timeline[:] = [(world.clock.now(), str(sup.state))]

                def record(ev: dict[str, Any]) -> None:
                    if ev.get("kind") == "transition":
                        timeline.append((world.clock.now(), str(ev.get("target", ""))))
                    if ev.get("kind") != "cycle":
                        return
                    t = world.truth
                    t0 = before.get("truth", t)
                    u, v, ang = grasp_relative(world, t0, pol.last)
                    lt = t.lettuce
                    hw = lt.half_width_at(u) if lt is not None and np.isfinite(u) else 0.0
                    from drivers.sim.teacher import SimTeacher
                    intended = float(SimTeacher().intended(t0).spt[0])
                    outcome = t.outcome
                    trial = Trial(
                        cycle=int(ev["cycle"]), lettuce=int(t.lettuce_index),
                        verdict=str(ev.get("outcome", "")), outcome=outcome,
                        cause=failure_cause(outcome, str(ev.get("outcome", "")), u, v, ang,
                                            max(hw, 5.0)),
                        bruised=bool(t.bruised), peak_pressure=float(t.peak_pressure),
                        damage_limit=float(t.damage_limit), mass=float(t.mass),
                        close_reason=str(ev.get("close_reason", "")),
                        fault=str(ev.get("fault", "") or ""), grasp_u=u, grasp_v=v,
                        axis_error_deg=ang,
                        spt=[] if pol.last is None else [float(x) for x in pol.last.spt],
                        intended_spt=intended,
                        hold_reliefs=int(ev.get("hold_reliefs", 0)),
                        hold_peak=float(ev.get("hold_peak", 0.0)), **peak_fields(t, timeline))
                    rows.append(trial)
                    if on_trial is not None:
                        on_trial(trial)

                sup.before_cycle.append(place)
                sup.event_hooks.append(record)
                async with sup:
                    await sup.wait_devices(15.0)
                    # a fault (e.g. a device deadline missed on a loaded host) is a trial's
                    # outcome, not the end of the run: reset and go on with the next head
                    stalls = 0
                    while len(rows) < len(schedule) and stalls < 3:
                        before_n = len(rows)
                        if sup.state in ("fault", "aborted"):
                            await sup.reset(sender="experiment")
                        await wait_for(sup.run_cycles(len(schedule) - len(rows)),
                                       timeout=(len(schedule) - len(rows)) * 60.0)
                        stalls = stalls + 1 if len(rows) == before_n else 0
    finally:
        if tmp is not None:
            tmp.cleanup()
    if len(rows) != len(schedule):
        raise CellError(f"{len(rows)} of {len(schedule)} scheduled cycles completed; see the "
                        "cell's log for the fault that stopped the run")
    return rows


def tally(trials: list[Trial]) -> dict[str, Any]:
    """Success, bruised and causes of a list of trials (JSON-ready)."""
    n = len(trials)
    causes = {c: sum(t.cause == c for t in trials) for c in CAUSES}
    per_head: dict[int, list[int]] = {}
    for t in trials:
        per_head.setdefault(t.lettuce, [0, 0])
        per_head[t.lettuce][0] += int(t.success)
        per_head[t.lettuce][1] += 1
    return {"n": n, "successes": sum(t.success for t in trials),
            "success_rate": (sum(t.success for t in trials) / n) if n else 0.0,
            "bruised": sum(t.bruised for t in trials), "causes": causes,
            "per_head": {str(k): {"successes": v[0], "n": v[1]}
                         for k, v in sorted(per_head.items())},
            "peak_pressure_max": max((t.peak_pressure for t in trials), default=0.0),
            "bruised_peaks": [{k: v for k, v in asdict(t).items() if k in _PEAK_KEYS}
                              for t in trials if t.bruised]}


# a bruised trial's identity and peaks, kept in a sweep's tally (which keeps no trial rows)
_PEAK_KEYS = ("cycle", "lettuce", "damage_limit", "peak_pressure", "peak_t", "peak_phase",
              "peak_world_state", "peak_finger", "peak_sensor", "peak_closing", "reading_peak",
              "reading_t", "reading_phase", "reading_finger", "reading_sensor", "hold_reliefs",
              "hold_peak")


def trials_json(trials: list[Trial]) -> list[dict[str, Any]]:
    return [asdict(t) for t in trials]


__all__ = ["CAUSES", "Schedule", "Scheduled", "Trial", "failure_cause", "grasp_relative",
           "peak_fields", "phase_at", "run_trials", "tally", "trials_json"]
