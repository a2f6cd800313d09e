"""The cell's state machine: states, transitions and guards only; no I/O (that lives in the
supervisor's phase coroutines).

    idle ─start→ capture ─captured→ predict ─predicted→ approach ─approached→
    close_until_threshold ─closed→ lift ─lifted→ place ─placed→ verify ─verified→ capture
    verify ─verified (stop requested / cycles done)→ stopping ─stopped→ idle

``missed`` (the fingers found nothing) goes from close straight to verify, which counts the
failure; ``empty`` (no lettuce found) goes from capture/predict to stopping. ``stop`` during
capture/predict goes to stopping at once (nothing has moved toward the lettuce yet); later in
the cycle it only marks the cycle as the last one, so a held lettuce is always placed first.
``abort`` goes to aborted from anywhere; ``fail`` goes to fault from every active state. The
cell leaves fault/aborted only when told: ``reset`` (→ idle) or ``start`` (→ capture).

The machine is used with the library's async engine (the supervisor passes an async listener),
so ``await machine.send(event)``; a refused event raises ``TransitionNotAllowed``.
"""

from __future__ import annotations

from typing import Any

from statemachine import State, StateMachine
from statemachine.exceptions import TransitionNotAllowed

CYCLE_STATES = ("capture", "predict", "approach", "close_until_threshold", "lift", "place",
                "verify")
MOTION_STATES = ("approach", "close_until_threshold", "lift", "place", "stopping")
#: states in which a phase coroutine runs
ACTIVE_STATES = (*CYCLE_STATES, "stopping")
RESTING_STATES = ("idle", "fault", "aborted")


class CellMachine(StateMachine):
    idle = State(initial=True)
    capture = State()
    predict = State()
    approach = State()
    close_until_threshold = State()
    lift = State()
    place = State()
    verify = State()
    stopping = State()
    fault = State()
    aborted = State()

    # operator commands
    start = (idle.to(capture, cond="devices_ready")
             | fault.to(capture, cond="devices_ready")
             | aborted.to(capture, cond="devices_ready"))
    stop = (capture.to(stopping) | predict.to(stopping)
            | approach.to.itself(internal=True) | close_until_threshold.to.itself(internal=True)
            | lift.to.itself(internal=True) | place.to.itself(internal=True)
            | verify.to.itself(internal=True))
    abort = (idle.to(aborted) | capture.to(aborted) | predict.to(aborted)
             | approach.to(aborted) | close_until_threshold.to(aborted) | lift.to(aborted)
             | place.to(aborted) | verify.to(aborted) | stopping.to(aborted)
             | fault.to(aborted))
    reset = fault.to(idle) | aborted.to(idle)

    # phase outcomes
    captured = capture.to(predict)
    predicted = predict.to(approach)
    approached = approach.to(close_until_threshold)
    closed = close_until_threshold.to(lift)
    missed = close_until_threshold.to(verify)
    lifted = lift.to(place)
    placed = place.to(verify)
    verified = (verify.to(fault, cond="too_many_failures")
                | verify.to(stopping, cond="stop_requested")
                | verify.to(capture, cond="more_cycles")
                | verify.to(stopping))
    empty = capture.to(stopping) | predict.to(stopping)
    stopped = stopping.to(idle)
    fail = (capture.to(fault) | predict.to(fault) | approach.to(fault)
            | close_until_threshold.to(fault) | lift.to(fault) | place.to(fault)
            | verify.to(fault) | stopping.to(fault))

    def __init__(self, *, max_consecutive_failures: int = 3, **kwargs: Any) -> None:
        # guard inputs, written by the supervisor (no I/O here)
        self.all_devices_present = False
        self.stop_is_requested = False
        self.cycles_left: int | None = None  # None = run until stopped
        self.consecutive_failures = 0
        self.max_consecutive_failures = max_consecutive_failures
        super().__init__(**kwargs)

    # ---------------------------------------------------------------- guards
    def devices_ready(self) -> bool:
        return self.all_devices_present

    def stop_requested(self) -> bool:
        return self.stop_is_requested

    def more_cycles(self) -> bool:
        return self.cycles_left is None or self.cycles_left > 0

    def too_many_failures(self) -> bool:
        return self.consecutive_failures >= self.max_consecutive_failures

    # ---------------------------------------------------------------- bookkeeping (no I/O)
    def on_stop(self) -> None:
        self.stop_is_requested = True

    def on_enter_idle(self) -> None:
        self.stop_is_requested = False

    def on_enter_capture(self) -> None:
        if self.cycles_left is not None:
            self.cycles_left -= 1

    @property
    def state_id(self) -> str:
        return str(self.current_state_value)

    def allowed(self) -> list[str]:
        """Event names the current state accepts (guards not evaluated)."""
        return sorted({str(e.id) for e in self.allowed_events})


__all__ = ["ACTIVE_STATES", "CYCLE_STATES", "MOTION_STATES", "RESTING_STATES", "CellMachine",
           "TransitionNotAllowed"]
