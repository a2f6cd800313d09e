"""One grasp cycle as the supervisor records it, and the policy it asks for the grasp."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

from cellctl.core.errors import DeviceTimeout
from drivers.messages import CloseResult


class GraspActionLike(Protocol):
    @property
    def position(self) -> Any: ...  # (3,) mm

    @property
    def rotation(self) -> Any: ...  # (3,3), columns [d2 d3 d1]

    @property
    def f(self) -> float: ...  # rad, finger configuration to pre-curl to

    @property
    def pre(self) -> float: ...  # rad, preshape of fingers 1 and 2

    @property
    def spt(self) -> Any: ...  # (3,) raw counts

    @property
    def vector(self) -> Any: ...  # (17,)


class PolicyLike(Protocol):
    """``policies.policy.Policy``: state → grasp (eq. 5), and the state-space SVM's score."""

    checksum: str

    def act(self, state: Any, ceiling: float) -> GraspActionLike: ...

    def state_score(self, state: Any) -> Any: ...  # float for one state


class PhaseTimeout(DeviceTimeout):
    """A state took longer than its timeout."""


@dataclass
class Cycle:
    """What one cycle saw, decided and did; its summary goes to the recording and the events."""

    number: int
    started: float
    phases: dict[str, float] = field(default_factory=dict)  # state → seconds spent in it
    state: Any = None  # (12,) the state the policy saw
    score: float | None = None  # the state-space one-class SVM's decision value
    action: Any = None  # GraspActionLike
    close: CloseResult | None = None
    outcome: str = ""  # success | failed | empty | fault | aborted | stopped
    fault: str = ""
    note: str = ""
    second_line: str = ""  # why the supervisor's tactile watch stopped the hand, if it did
    hold_reliefs: int = 0  # times the grip guard eased the fingers while holding
    hold_peak: float = 0.0  # raw counts: the highest sensor the grip guard saw while holding
    finished: bool = False
    frame: Any = None  # the capture's DepthFrame

    def summary(self, now: float) -> dict[str, Any]:
        out: dict[str, Any] = {
            "cycle": self.number, "outcome": self.outcome, "fault": self.fault,
            "note": self.note, "duration_s": round(now - self.started, 6),
            "phases": {k: round(v, 6) for k, v in self.phases.items()},
            "score": self.score, "second_line": self.second_line,
            "hold_reliefs": self.hold_reliefs, "hold_peak": self.hold_peak,
        }
        if self.close is not None:
            out["close_reason"] = self.close.reason
            out["close_finger"] = self.close.finger
            out["close_spt"] = [float(v) for v in self.close.spt]
            out["close_overshoot"] = [float(v) for v in self.close.overshoot]
        return out


__all__ = ["Cycle", "GraspActionLike", "PhaseTimeout", "PolicyLike"]
