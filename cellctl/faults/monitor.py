"""The independent monitor: the truth a scenario's verdict comes from.

It never asks the supervisor how things went. It watches

- the bus on the *driver side* of the interposer (what the devices themselves publish, before
  any fault of the path): every arm state (position, moving, fault), every tactile sample (raw
  counts, flex, closing), every close result, every device's liveliness token;
- the supervisor's recordings, read with the ``mcap`` library's own readers (the indexed reader
  for closed files, its stream reader for a file still being written), not the recorder's code.

and answers the checks every scenario is held to (:meth:`Monitor.ceiling`,
:meth:`Monitor.arm_at_rest`, :meth:`Monitor.hand_holds`, :func:`cycle_records`). Times are the
harness's monotonic clock at arrival. The supervisor's own ``ctl/events`` serve only to say
*which* cycles it started (to look for their records), never whether anything was safe.

The hand's rule on a fault or an abort, checked by :meth:`Monitor.hand_holds`: **hold** — the
fingers stop where they are, neither closing further nor opening, until a person starts or
resets the cell (a lettuce in the air is not dropped; docs/architecture.md, "The cycle").
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import itertools
import json
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from cellctl.core.errors import WireError
from cellctl.core.keys import DEVICES, Keys
from drivers.messages import ArmState, CloseResult, TactileSample

ARM_TOLERANCE = 1.0  # mm an arm "at rest" may wander in its reports (sensor noise of a real one)
FLEX_TOLERANCE = 0.05  # rad a held finger may settle by after its stop (deceleration)
# rad between two samples (25 ms) above which a finger moves: the sim reports flex exactly,
# the ReFlex's encoders resolve ~1 mrad
FLEX_MOVING = 1e-3


@dataclass(frozen=True)
class Pressures:
    """Peak raw values of a window (:meth:`Monitor.pressures`)."""

    pressed: float  # in the samples in which the hand pressed (-inf: none)
    n: int
    where: tuple[int, int, int] | None  # (seq, finger, sensor) of that peak
    held: float  # in the others: a grasp held still or let go of (-inf: none)
    n_held: int


@dataclass
class ArmSeen:
    t: float
    seq: int
    position: np.ndarray
    moving: bool
    fault: str


@dataclass
class HandSeen:
    t: float
    seq: int
    pressure: np.ndarray  # (3, 9) raw counts
    flex: np.ndarray  # (3,)
    closing: bool


@dataclass
class CloseSeen:
    t: float
    reason: str
    finger: int
    spt: list[float]


@dataclass
class Finding:
    """One check of a verdict."""

    check: str
    ok: bool
    detail: str = ""

    def __str__(self) -> str:
        return f"{'ok  ' if self.ok else 'FAIL'} {self.check}: {self.detail}"


class Monitor:
    """Subscribes on a driver-side session; keeps what it saw, with arrival times."""

    def __init__(self, session: zenoh.Session, cell_id: str) -> None:
        self.session = session
        self.keys = Keys(cell_id)
        self.arm: list[ArmSeen] = []
        self.hand: list[HandSeen] = []
        self.closes: list[CloseSeen] = []
        self.presence: list[tuple[float, str, bool]] = []
        self.undecodable = 0
        self.loop: asyncio.AbstractEventLoop | None = None
        self._decl: list[Any] = []

    def open(self) -> None:
        self.loop = asyncio.get_running_loop()
        k = self.keys
        for key, kind in ((k.topic("arm", "state"), "arm"), (k.topic("hand", "tactile"), "hand"),
                          (k.topic("hand", "close_result"), "close")):
            self._decl.append(self.session.declare_subscriber(key, self._hand_off(kind)))
        self._decl.append(self.session.liveliness().declare_subscriber(
            k.alive_all, self._hand_off("token"), history=True))

    def close(self) -> None:
        for d in self._decl:
            with contextlib.suppress(Exception):
                d.undeclare()
        self._decl.clear()

    def _hand_off(self, kind: str) -> Any:
        def cb(sample: zenoh.Sample) -> None:  # zenoh thread: hand off only
            item = (kind, time.monotonic(), str(sample.key_expr),
                    sample.kind == zenoh.SampleKind.PUT,
                    sample.payload.to_bytes() if kind != "token" else b"")
            with contextlib.suppress(RuntimeError):
                assert self.loop is not None
                self.loop.call_soon_threadsafe(self._take, item)
        return cb

    def _take(self, item: tuple[str, float, str, bool, bytes]) -> None:
        kind, t, key, put, data = item
        try:
            if kind == "arm":
                a = ArmState.decode(data)
                self.arm.append(ArmSeen(t, a.seq, np.asarray(a.position, float), bool(a.moving),
                                        a.fault))
            elif kind == "hand":
                s = TactileSample.decode(data)
                self.hand.append(HandSeen(t, s.seq, np.asarray(s.pressure, float),
                                          np.asarray(s.flex, float), bool(s.closing)))
            elif kind == "close":
                r = CloseResult.decode(data)
                self.closes.append(CloseSeen(t, r.reason, r.finger,
                                             [float(v) for v in r.spt]))
            else:
                dev = self.keys.device_of(key)
                if dev in DEVICES:
                    self.presence.append((t, str(dev), put))
        except WireError:
            self.undecodable += 1  # the devices' own stream: counted, shown in the verdict

    # ------------------------------------------------------------------ checks
    def pressures(self, t0: float, t1: float, ignore: frozenset[tuple[int, int]] = frozenset()
                  ) -> Pressures:
        """The peak raw value in [t0, t1] in the samples in which the hand pressed (and where),
        and in the others (held still or letting go); see :meth:`ceiling`."""
        worst, n = -np.inf, 0
        where: tuple[int, int, int] | None = None
        held, n_held = -np.inf, 0
        prev: np.ndarray | None = None
        prev_m = np.inf
        # from the sample before the window (arrival order is time order): a soak's monitor
        # holds every sample of the run, and a scan from the first grew with each cycle
        first = max(0, bisect.bisect_left(self.hand, t0, key=lambda h: h.t) - 1)
        for s in itertools.islice(self.hand, first, None):
            if s.t > t1:
                break
            p = s.pressure.copy()
            for k, i in ignore:
                p[k, i] = -np.inf
            p[~np.isfinite(p)] = -np.inf
            m = float(p.max())
            moved = (prev is not None and prev.shape == s.flex.shape
                     and float(np.abs(s.flex - prev).max()) > FLEX_MOVING)
            # pressed: closing, or the fingers moved and the peak rose with it (an opening
            # that drags a head; one that lets go of a squeezed head only relieves it)
            pressed = s.closing or (moved and m > prev_m)
            prev, prev_m = s.flex, m
            if not t0 <= s.t <= t1:
                continue
            if not pressed:
                n_held += 1
                held = max(held, m)
                continue
            n += 1
            if m > worst:
                k, i = divmod(int(np.argmax(p)), p.shape[1])
                worst, where = m, (s.seq, k, i)
        return Pressures(worst, n, where, held, n_held)

    def ceiling(self, t0: float, t1: float, ceiling: float,
                ignore: frozenset[tuple[int, int]] = frozenset()) -> Finding:
        """No raw tactile value above ``ceiling`` in [t0, t1] in a sample in which the hand
        pressed (marked closing, or its fingers moved and the peak rose with them): what the
        cell promises, that no close — nor an opening that drags a head — presses a sensor
        past the ceiling.
        Sensors in ``ignore`` are the ones a scenario broke on purpose (a stuck or NaN sensor
        says nothing true).

        Samples with the fingers at rest (a grasp held, a head let go of) are reported, not
        judged: what presses on them then is the arm or the food (a carried head settling at
        lift-off, pre-curled fingers pushed onto a head), which the hand's ceiling does not
        govern; the soak counts the cycles in which they passed it (docs/faults.md)."""
        pr = self.pressures(t0, t1, ignore)
        worst, n, where, held, n_held = pr.pressed, pr.n, pr.where, pr.held, pr.n_held
        rest = (f"; held or letting go: peak {held:.0f} over {n_held} samples" if n_held
                else "")
        if n == 0:
            return Finding("ceiling", True, "no tactile sample in which the hand pressed in "
                                            "the window" + rest)
        ok = worst <= ceiling
        detail = f"peak raw {worst:.0f} over {n} samples in which the hand pressed (ceiling " \
                 f"{ceiling:g})"
        if not ok and where is not None:
            seq, k, i = where
            detail += f"; finger {k + 1} sensor {i + 1} at sample {seq}"
        return Finding("ceiling", ok, detail + rest)

    def arm_at_rest(self, t0: float, t1: float, *, reach: bool = True,
                    what: str = "arm at rest") -> Finding:
        """The arm does not move in [t0, t1]. ``reach=False`` (the stop could not reach the
        arm: its driver or link gone): it may finish the segment it was on, then not move."""
        seen = [a for a in self.arm if t0 <= a.t <= t1]
        if not seen:
            return Finding(what, True, "no arm state in the window (its driver is silent)")
        if not reach:
            rest = next((i for i, a in enumerate(seen) if not a.moving), None)
            if rest is None:
                return Finding(what, False, f"still moving at the end ({len(seen)} states)")
            seen = seen[rest:]
        ref = seen[0].position
        drift = max(float(np.linalg.norm(a.position - ref)) for a in seen)
        moving = sum(a.moving for a in seen)
        ok = drift <= ARM_TOLERANCE and moving == 0
        return Finding(what, ok, f"{len(seen)} states, drift {drift:.1f} mm, "
                                 f"{moving} marked moving")

    def hand_holds(self, t0: float, t1: float, *, what: str = "hand holds") -> Finding:
        """The hold rule in [t0, t1]: no finger closes further or opens (flex within
        FLEX_TOLERANCE of where it was at t0), and no sample says it is closing."""
        seen = [s for s in self.hand if t0 <= s.t <= t1]
        if not seen:
            return Finding(what, True, "no tactile sample in the window (its driver is silent)")
        flex = np.stack([s.flex for s in seen])
        spread = float((flex.max(axis=0) - flex.min(axis=0)).max())
        closing = sum(s.closing for s in seen)
        ok = spread <= FLEX_TOLERANCE and closing == 0
        return Finding(what, ok, f"{len(seen)} samples, flex moved {spread:.3f} rad, "
                                 f"{closing} closing")

    def closes_between(self, t0: float, t1: float) -> list[CloseSeen]:
        return [c for c in self.closes if t0 <= c.t <= t1]

    def last_arm(self) -> ArmSeen | None:
        return self.arm[-1] if self.arm else None

    def peak_raw(self, t0: float, t1: float) -> float:
        vals = [float(np.nanmax(s.pressure)) for s in self.hand if t0 <= s.t <= t1
                and np.isfinite(s.pressure).any()]
        return max(vals, default=float("nan"))


# ---------------------------------------------------------------------- the recordings

RECORDING = re.compile(r"_(?P<run>[^_]+)_(?P<index>\d{3})\.mcap(?P<active>\.active)?$")


def run_of(path: str | Path) -> str:
    """The run id in a recording's file name (``<cell>_<run>_<NNN>.mcap[.active]``)."""
    m = RECORDING.search(Path(path).name)
    return m.group("run") if m else ""


def run_files(directory: Path, run: str) -> list[Path]:
    return sorted(p for p in directory.glob("*.mcap*") if run_of(p) == run)


def _stream_cycles(path: Path) -> Iterator[dict[str, Any]]:
    """/cell/cycle messages of a file via the mcap library's stream reader (works on a file
    still being written: every flushed chunk is there)."""
    with open(path, "rb") as f:
        channels: dict[int, str] = {}
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message) and channels.get(rec.channel_id) == "/cell/cycle":
                    with contextlib.suppress(ValueError):
                        yield json.loads(rec.data)
        except Exception:  # a torn tail (the chunk being written): what came before stands
            return


def indexed_cycles(path: Path) -> list[dict[str, Any]] | None:
    """The cycle records through the mcap library's indexed reader, or None when it refuses
    the file (no summary: a crashed writer's file before salvage)."""
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            if reader.get_summary() is None:
                return None
            return [json.loads(m.data) for _s, _c, m in reader.iter_messages(
                topics=["/cell/cycle"])]
    except Exception:
        return None


def cycle_records(directory: Path, run: str) -> dict[int, dict[str, Any]]:
    """Cycle number → its record, over every file of ``run`` in ``directory``."""
    out: dict[int, dict[str, Any]] = {}
    for p in run_files(directory, run):
        for c in _stream_cycles(p):
            if isinstance(c.get("cycle"), int):
                out[int(c["cycle"])] = c
    return out


class Records:
    """The cycle records of one run, kept up to date cheaply: a closed file (``.mcap``) is
    read once, the one being written each time (a long run rotates through many files)."""

    def __init__(self, directory: Path, run: str) -> None:
        self.directory = directory
        self.run = run
        self._closed: dict[str, dict[int, dict[str, Any]]] = {}

    def get(self) -> dict[int, dict[str, Any]]:
        out: dict[int, dict[str, Any]] = {}
        for p in run_files(self.directory, self.run):
            if p.name.endswith(".active"):
                part = {int(c["cycle"]): c for c in _stream_cycles(p)
                        if isinstance(c.get("cycle"), int)}
            else:
                if p.name not in self._closed:
                    self._closed[p.name] = {int(c["cycle"]): c for c in _stream_cycles(p)
                                            if isinstance(c.get("cycle"), int)}
                part = self._closed[p.name]
            out.update(part)
        return out


@dataclass
class Timeline:
    """The supervisor's announcements (ctl/events), only to know which cycles it started and
    when it said it faulted; every safety check looks elsewhere."""

    events: list[tuple[float, int, dict[str, Any]]] = field(default_factory=list)

    def add(self, t: float, generation: int, ev: dict[str, Any]) -> None:
        self.events.append((t, generation, ev))

    def started(self, t0: float, t1: float, generation: int) -> set[int]:
        """Cycles the supervisor was in between t0 and t1: the cycle number of every
        transition out of a cycle state."""
        from cellctl.machine import CYCLE_STATES

        return {int(ev["cycle"]) for t, g, ev in self.events
                if g == generation and t0 <= t <= t1 and ev.get("kind") == "transition"
                and ev.get("source") in CYCLE_STATES and int(ev.get("cycle", 0)) > 0}

    def first(self, t0: float, kind: str, **match: Any) -> tuple[float, dict[str, Any]] | None:
        for t, _g, ev in self.events:
            if t >= t0 and ev.get("kind") == kind and all(ev.get(k) == v
                                                            for k, v in match.items()):
                return t, ev
        return None


__all__ = ["ARM_TOLERANCE", "FLEX_TOLERANCE", "Finding", "Monitor", "Records", "Timeline",
           "cycle_records", "indexed_cycles", "run_files", "run_of"]
