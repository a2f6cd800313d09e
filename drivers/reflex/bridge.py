"""The ReFlex bridge: the 40 Hz sample loop over any ``Hand`` backend, with close-until-threshold
enforced here, at the edge (on the Pi), never through a round trip to the cell PC.

Close until threshold (paper §V-C; docs/architecture.md, "The cycle"):

1. optionally pre-curl the fingers to the finger configuration ``flex_start`` and set the
   preshape, then close every finger at ``speed``; a finger that shows contact (a sensor
   ``contact_level`` above its reading at the start) drops to ``final_speed`` (the slower final
   approach bounds the overshoot between 25 ms samples). Nothing can be predicted before a
   finger first touches, so both speeds are capped: a first touch travels at most
   ``max_travel`` before a stop decided on the touching sample has taken effect;
2. in every tactile sample compute each finger's significant pressure (mean of its values at or
   above 70 % of its maximum — the same number as :func:`drivers.reflex.tactile.
   significant_pressure`); in the **same sample** in which ANY finger reaches its threshold the
   whole gripper stops closing (the paper: "when the significant pressure threshold is met in one
   of its fingers, the gripper stops closing");
3. the hard ``ceiling`` is never passed: a sensor at or above it stops at once, and the close stops
   predictively when, rising as fast as it has in the last samples, a sensor would reach the
   ceiling before a stop decided on the *next* sample could take effect. That stop latency is
   the sample period + the oldest a sample may be when the bridge handles it + the hand's
   command lag + the travel while the finger decelerates (v/2a), from config or the backend's
   own figures (the real ReFlex: commands land 40–130 ms late). The same rule covers a threshold
   stop on a late hand: the pressure goes on rising after it for that long, and the previous
   sample already checked that it stays under the ceiling. A sensor at the saturation level
   (127 counts) can no longer show how hard it is pressed, so it counts as at the ceiling;
4. a bridge that has fallen behind its input (a sample older than ``max_sample_age`` when it is
   handled) stops the close (reason ``behind``) instead of deciding on stale pressure;
5. a close asking for a ceiling above the bridge's own ``max_ceiling`` is refused;
6. after the stop the bridge keeps watching while the fingers come to rest (the settle samples
   plus the hand's stop latency) and reports the peak significant pressure seen
   (``peak_after_stop``) and the overshoot.

The per-sample work is plain Python over one ``tolist()`` of the 3×9 array: at this size it is
several times faster than numpy (whose per-call overhead dominates 27 values) and allocates only
the list (see bench/bench_bridge.py).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cellctl.core import aio, log
from cellctl.core.clock import Clock
from cellctl.core.errors import CommandRefused, ConfigError, DeviceError
from cellctl.core.limits import SENSOR_FLOOR, TACTILE_SATURATION
from drivers.base import Hand
from drivers.messages import (
    N_FINGERS,
    Ack,
    CloseCommand,
    CloseResult,
    HandCommand,
    TactileSample,
)
from drivers.reflex.tactile import SIGNIFICANT_FRACTION

# Actions the per-sample step asks the loop to perform (ints: no allocation per sample).
NONE, STOP, SET_VELOCITY, SET_POSITION = 0, 1, 2, 3

# Close phases.
NOT_STARTED, PRECURL, CLOSING, SETTLING, DONE = -1, 0, 1, 2, 3



@dataclass
class BridgeConfig:
    # raw counts: a finger with a sensor this far above its reading at the close's start has
    # contact (the slower final approach starts); used besides the backend's own contact flags
    contact_level: float = 5.0
    # s from a command to the fingers obeying it (worst case); None = the hand backend's own
    # figure (the ReFlex hand node: 0.13 s, commands land 40–130 ms late). Part of the stop
    # latency the predictive ceiling looks ahead by; set it from a measurement on the hand
    command_lag: float | None = None
    # rad/s² at which a closing finger comes to rest once the stop has landed; None = the
    # backend's figure. A finger at v travels v²/2a further: v/2a more of stop latency
    deceleration: float | None = None
    # s (bridge clock): a sample older than this when the bridge handles it means the bridge is
    # behind its hand: the close stops (reason "behind") instead of deciding on stale pressure.
    # Also part of the stop latency (the next sample may be this old when it decides)
    max_sample_age: float = 0.05
    # samples: the rate of rise is the steepest one-sample rise among the last this many (a
    # noisy rise is taken at its steep end)
    rise_window: int = 3
    # × the observed rate of rise when predicting the ceiling: leaves stiffen as they compact
    # (pressure ∝ d·(1 + d/20 mm)), so the rise steepens within the lookahead (~10 % over 0.2 s
    # at the final speed in the sim); 1.25 covers that and a rise steepening as more sensors
    # touch
    rise_margin: float = 1.25
    # × the rate of rise instead, while a finger that has not touched yet is still closing: the
    # food couples the fingers, and a free finger landing within the stop latency shoves the
    # head into the others (measured with a 40–130 ms late hand: the thumb's rise doubled
    # after the stop, one close in 200 reached 108)
    free_margin: float = 2.0
    # raw counts the predicted peak must stay under the ceiling by: the fingers come to rest
    # where the prediction put them, and a sensor at rest reads its pressure ± its noise
    # (σ 0.7 counts in the sim after TakkTile's < 0.01 N, rounded to whole counts), so a grip
    # predicted to settle at 99.6 read 101 (3 of 40 rate-20 runs of 120 closes). 3 counts is
    # over 4σ of that noise with the half count of rounding
    noise_margin: float = 3.0
    # rad a finger may travel after the bridge first sees it touch before a stop decided on
    # that sample can have taken effect: nothing can be predicted before the rise is seen, so
    # the bridge caps the closing speed v so that v·(stop latency) + v²/2a stays within it. 0.1
    # rad is ~10 mm at the distal sensors: ≤ 60 counts on the stiffest sim heads (3.6 counts/mm,
    # doubling at 20 mm). With the real ReFlex's 130 ms lag that caps the speed at ~0.44 rad/s;
    # a hand that obeys at once is not capped below ~1.3 rad/s
    max_travel: float = 0.1
    # rad and s: after the touching fingers were held, a finger closing on whose flex has not
    # advanced by progress_step for progress_time (beyond the stop latency, in which a
    # command may still be landing) makes no more progress toward the head: blocked (stalled
    # on a flank, a tip on the table) or at the end of its travel. The close then ends as a
    # ceiling stop and the cell lifts with the fingers that pressed, as a whole-hand stop
    # does (waiting for it ran closes to their 4 s timeout: a miss, 1–3 of 70 per Fig. 7 row
    # and 2 of 400 in the late soak). 0.01 rad is ~1 mm at the fingertip, well above the
    # encoder's step; a finger at the final speed 0.3 rad/s advances it in 33 ms
    progress_step: float = 0.01
    progress_time: float = 0.1
    # share (0–1) of the hand's command lag the threshold stop leads by: a finger in its final
    # approach stops when its significant pressure, rising as in its last sample, would meet
    # its threshold by the time the stop has landed (this sample's age + share × command lag +
    # the slow-down's v/2a), so it settles ON the threshold instead of past it. With the hand
    # 50–100 ms late the pressure ran on 8.6 counts (median; 90th percentile 15.5, max 21)
    # after the stop, the held grip passed 0.85 of the bruise limit in 6 of 28 closes that
    # stopped under it, and the dose bruised them during the carry (97 % of the dose accrued
    # while held). The command lag is the worst case: leading by all of it stops short by up
    # to (lag range) × rise, a weaker grip. 0 (the default) = the paper's stop in the
    # crossing sample only; cellctl run's embedded cell sets 0.75 (cellctl.run.EMBEDDED_HAND).
    # A lead stop reports reason "threshold" in a sample before the crossing
    threshold_lead: float = 0.0
    # raw counts: the bridge's own hard ceiling. A close asking for a higher one is refused,
    # not capped: the cell PC and the hand then disagree about the food's safety limit (a
    # misconfiguration or a forged command), and a person must settle which is right; capping
    # would let the cell's config, logs and second watch claim a ceiling the hand never applied
    max_ceiling: float = 100.0
    # raw counts at which a sensor saturates: at or above it the reading is treated as ceiling
    saturation: float = TACTILE_SATURATION
    # samples watched after the stop while the fingers come to rest (peak_after_stop), besides
    # the hand's own stop latency
    settle_samples: int = 3
    # rad: pre-curl / preshape counts as reached within this of its target
    precurl_tolerance: float = 0.05
    # s (sample time): stop waiting for the pre-curl and start closing after this long
    precurl_timeout: float = 1.5
    # s (bridge clock): no sample for this long during a close → stop the hand and fail the close
    stall_timeout: float = 0.2
    # s (bridge clock) of unbroken read failures after which the bridge gives up: the node goes
    # down (liveliness token withdrawn) and systemd restarts it, instead of lingering "alive"
    read_fail_limit: float = 5.0

    def __post_init__(self) -> None:
        for name in ("contact_level", "saturation", "precurl_tolerance", "precurl_timeout",
                     "stall_timeout", "read_fail_limit", "max_sample_age", "rise_margin",
                     "free_margin", "progress_time", "threshold_lead", "noise_margin",
                     "max_ceiling", "command_lag", "deceleration", "max_travel"):
            v = getattr(self, name)
            if v is None and name in ("command_lag", "deceleration"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0 \
                    or not math.isfinite(v):
                raise ConfigError(f"hand.node.{name} must be a finite number >= 0, got {v!r}",
                                  field=f"hand.node.{name}")
        for name in ("stall_timeout", "saturation", "max_sample_age", "max_ceiling",
                     "deceleration", "max_travel", "progress_step"):
            v = getattr(self, name)
            if v is not None and v <= 0:
                raise ConfigError(f"hand.node.{name} must be > 0, got {v!r}",
                                  field=f"hand.node.{name}")
        if self.threshold_lead > 1.0:
            raise ConfigError(f"hand.node.threshold_lead must be a share in 0..1 of the hand's "
                              f"command lag, got {self.threshold_lead}",
                              field="hand.node.threshold_lead")
        for name in ("rise_margin", "free_margin"):
            if getattr(self, name) < 1.0:
                raise ConfigError(f"hand.node.{name} must be >= 1 (it only adds caution), got "
                                  f"{getattr(self, name)}", field=f"hand.node.{name}")
        if self.noise_margin >= self.max_ceiling:
            raise ConfigError(f"hand.node.noise_margin {self.noise_margin} leaves no room under "
                              f"the ceiling {self.max_ceiling}: every close would stop at once; "
                              "set it to a few counts (the sensors' noise)",
                              field="hand.node.noise_margin")
        if self.max_ceiling > self.saturation:
            raise ConfigError(f"hand.node.max_ceiling {self.max_ceiling} is above the sensor "
                              f"saturation {self.saturation}, where a sensor can no longer show "
                              "it; set it lower", field="hand.node.max_ceiling")
        for name, lo, hi in (("settle_samples", 0, 100), ("rise_window", 1, 40)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ConfigError(f"hand.node.{name} must be an int in {lo}..{hi}, got {v!r}",
                                  field=f"hand.node.{name}")


def safe_speed(travel: float, latency: float, decel_time: float) -> float:
    """The speed v (rad/s) at which v·latency + v²·decel_time (= v²/2a) equals ``travel``."""
    if decel_time <= 0.0:
        return travel / latency
    return (-latency + math.sqrt(latency * latency + 4.0 * decel_time * travel)) / (
        2.0 * decel_time)


def significant_pressure_rows(rows: list[list[float]], out: list[float],
                              maxima: list[float]) -> None:
    """Significant pressure of each finger from nested lists (paper §V-C), into ``out``;
    each finger's maximum into ``maxima``. Same numbers as ``tactile.significant_pressure``."""
    frac = SIGNIFICANT_FRACTION
    for k in range(N_FINGERS):
        row = rows[k]
        m = max(row)
        maxima[k] = m
        if m <= 0.0:
            out[k] = 0.0
            continue
        lim = frac * m
        total = 0.0
        count = 0
        for v in row:
            if v >= lim:
                total += v
                count += 1
        out[k] = total / count


class CloseRun:
    """The state of one close: fed one sample at a time by the bridge loop.

    ``command_lag`` (s) and ``deceleration`` (rad/s²) are the hand's: with the period and the
    config's ``max_sample_age`` they make the stop latency the predictive ceiling looks ahead by.
    """

    def __init__(self, cmd: CloseCommand, cfg: BridgeConfig, latest: TactileSample | None,
                 period: float, command_lag: float, deceleration: float) -> None:
        self.cmd = cmd
        self.cfg = cfg
        self.period = period
        self.command_lag = command_lag
        # s of full-speed travel per rad/s of finger speed that the slow-down adds (v/2a; a
        # hand that stops at once has an infinite deceleration: 0.5 / inf is 0)
        self.decel_time = 0.5 / deceleration
        # s: from this sample to where a stop decided on the next one has taken effect
        self.latency = period + cfg.max_sample_age + command_lag
        self.max_lag = 0.0  # s: worst age of a sample when processed (bridge behind its hand)
        self.thr = [float(t) for t in cmd.thresholds]
        # a saturated sensor cannot show whether it passed the ceiling: saturation caps it
        self.ceiling = min(float(cmd.ceiling), cfg.saturation)
        # what a prediction must stay under: the ceiling less the sensors' noise at rest
        self.predict_below = self.ceiling - cfg.noise_margin
        # the fastest a finger may close: one first touching the food at this speed travels
        # max_travel before a stop decided on the touching sample takes effect
        self.speed_cap = safe_speed(cfg.max_travel, self.latency, self.decel_time)
        self.speed = min(float(cmd.speed), self.speed_cap)
        self.final_speed = min(float(cmd.final_speed), self.speed)
        # Attributes declared without a value are set before anything reads them (by the
        # first sample, the close's start or its stop): a read before that raises instead of
        # deciding on a made-up 0.
        self.phase = NOT_STARTED  # the first sample issues the first command
        self.t0: float  # s (sample time): the first sample's; the close's and the pre-curl's start
        self.fast: list[bool]  # finger k still closes at full speed (set as the close starts)
        self.touched = [False] * N_FINGERS  # finger k has shown contact in this close
        # finger k stopped on its own (predicted past the ceiling while another finger had yet
        # to touch), and whether its stop has landed (its flex no longer moves)
        self.held = [False] * N_FINGERS
        self.rested = [False] * N_FINGERS
        self.held_until = [0.0] * N_FINGERS  # sample time by which its stop has landed
        self.hold_finger = -1  # the finger whose prediction first stopped the touching ones
        self.touch_flex = [0.0] * N_FINGERS  # rad: each finger's flex at its first touch
        # rad, s: each finger's furthest flex so far and the sample time it got there (by at
        # least progress_step): a finger closing on that stops advancing is blocked
        self.best_flex = [-math.inf] * N_FINGERS
        self.progress_t = [0.0] * N_FINGERS
        self.velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
        cur_flex = [0.0] * N_FINGERS if latest is None else [float(f) for f in latest.flex]
        cur_pre = 0.0 if latest is None else float(latest.preshape)
        self.target_flex: tuple[float, float, float] = (
            (cmd.flex_start, cmd.flex_start, cmd.flex_start) if cmd.flex_start is not None
            else (cur_flex[0], cur_flex[1], cur_flex[2]))
        self.target_pre = cmd.preshape if cmd.preshape is not None else cur_pre
        self.precurl = cmd.flex_start is not None or cmd.preshape is not None
        self.spt = [0.0] * N_FINGERS
        self.maxima = [0.0] * N_FINGERS
        # per sensor: its reading when the close started (its offset), for contact detection
        self.base: list[list[float]]
        self.prev_max: list[float] | None = None
        self.prev_spt = [0.0] * N_FINGERS  # each finger's significant pressure last sample
        # per finger: its last rise_window one-sample rises of the significant pressure,
        # counts/s (the threshold stop's lead uses their mean: one sample's rise jumps as
        # sensors enter and leave the top 30 %)
        self.spt_rises: list[list[float]] = [[] for _ in range(N_FINGERS)]
        self.lead = 0.0  # s: the lead of a threshold stop predicted ahead (for the log)
        self.prev_flex: list[float]  # the last sample's flex and seq
        self.prev_seq: int
        # per finger: the last rise_window one-sample rises of its highest sensor, counts/s
        self.rises: list[list[float]] = [[] for _ in range(N_FINGERS)]
        self.lookahead = 0.0  # s: the stop latency of the last prediction (for the log)
        self.samples = 0
        self.reason = ""  # why the close stopped: "" until it does
        # the stop: the finger that decided it (-1: none), its sample and significant
        # pressures, the peak pressures while settling and how many samples to settle
        self.finger: int
        self.stop_sample: TactileSample
        self.stop_spt: list[float]
        self.peak: list[float]
        self.settled = 0
        self.settle_n: int
        self.result: CloseResult | None = None
        self.error: BaseException | None = None
        self.done = asyncio.Event()

    # ------------------------------------------------------------------ per sample

    def step(self, s: TactileSample, now: float | None = None) -> int:
        """Process one sample; return the action the loop must issue now (before publishing).

        ``now`` (the bridge clock, same time base as the backend's stamps) tells how old the
        sample is: one older than ``max_sample_age`` stops the close (the fingers have moved on
        since; deciding on it would be deciding on the past)."""
        rows = s.pressure.tolist()
        spt = self.spt
        mx = self.maxima
        significant_pressure_rows(rows, spt, mx)
        if self.phase == SETTLING:
            return self._settle()
        if self.phase == DONE:
            return NONE
        self.samples += 1
        if self.phase == NOT_STARTED:
            self.t0 = s.stamp
            cap = 0.5 * self.cfg.contact_level
            self.base = [[min(v, cap) for v in row] for row in rows]
        # --- stop decisions, in order of precedence (safety first)
        ceiling = self.ceiling
        below = self.predict_below
        thr = self.thr
        # (plain loops and ifs, not max(): this runs on every sample; see the module's doc)
        hard = -1
        hard_v = 0.0
        for k in range(N_FINGERS):
            if mx[k] >= ceiling and mx[k] > hard_v:
                hard, hard_v = k, mx[k]
        if hard >= 0:
            return self._stop(s, "ceiling", hard)
        # several fingers in one sample: report the one furthest past its own threshold
        # (ties: the lowest index)
        best = -1
        best_ratio = 0.0
        for k in range(N_FINGERS):
            r = spt[k] / thr[k]
            if r >= 1.0 and r > best_ratio:
                best, best_ratio = k, r
        if best >= 0:
            return self._stop(s, "threshold", best)
        if now is not None:
            age = now - s.stamp
            if age > self.max_lag:
                self.max_lag = age
            if age > self.cfg.max_sample_age:
                return self._stop(s, "behind", -1)
        flex = s.flex.tolist()
        prev = self.prev_max
        hold = False  # a finger was stopped on its own in this sample
        if prev is not None:
            # the hand samples every period whatever their arrival jitter (the ROS node's
            # hand_state comes in bursts after a /set_speed stall): time by sample count
            steps = s.seq - self.prev_seq
            dt = (steps if steps > 0 else 1) * self.period
            window = self.cfg.rise_window
            pflex = self.prev_flex
            vel = self.velocity
            touched = self.touched
            contact = s.contact.tolist()
            free = False  # a finger not touching yet is still closing: it may land and push
            # a touching finger opening while the close drives it shut is back-driven past its
            # motor's stall: the head slides toward it, and the others' rise steepens once it
            # stops giving way (sim: 3–6 counts a sample, then 12 in the stop's last travel:
            # 102 at rest). Its rise is taken at the free margin too
            yielding = False
            for k in range(N_FINGERS):
                if not touched[k]:
                    touched[k] = self._touching(k, rows[k]) or any(contact[k])
                    if touched[k]:
                        self.touch_flex[k] = flex[k]
                    elif flex[k] - pflex[k] > 1e-6:
                        free = True
                elif pflex[k] - flex[k] > 1e-6 and self.phase == CLOSING:
                    yielding = True
            margin = self.cfg.free_margin if free or yielding else self.cfg.rise_margin
            held, rested = self.held, self.rested
            for k in range(N_FINGERS):
                hist = self.rises[k]
                if held[k] and not rested[k]:
                    if hold or (flex[k] - pflex[k] > 1e-6 and s.stamp <= self.held_until[k]):
                        # stopped in this sample, or its stop has not landed yet: the rise
                        # until it does was predicted to stay under the ceiling when it was
                        # held (watched again after the stop latency, moving or not)
                        continue
                    # at rest: from now on its rise is the others pushing the head into it
                    rested[k] = True
                    hist.clear()
                hist.append((mx[k] - prev[k]) / dt)
                if len(hist) > window:
                    del hist[0]
                rate = max(hist)
                if rate > 0.0:
                    # the finger's speed: as commanded or as seen (a slow-down may not have
                    # landed yet), whichever is faster
                    v = (flex[k] - pflex[k]) / dt
                    if vel[k] > v:
                        v = vel[k]
                    la = self.latency + v * self.decel_time
                    if mx[k] + margin * rate * la >= below:
                        self.lookahead = la
                        if not (free and self.phase == CLOSING and not held[k]):
                            return self._stop(s, "ceiling", k)
                        # a finger has yet to touch: every finger that touches stops, as in a
                        # whole-hand stop, and the free ones close on to reach the head
                        # (stopping them too left them short of it, 2–21 counts, and the head
                        # slipped, with a 50–100 ms late hand). One landing within the stop
                        # latency shoves the head into the others: the free margin covers
                        # that, as for a whole stop; one landing later is seen by them
                        for j in range(N_FINGERS):
                            # pressing: its sensors show it (a backend's contact flag at 1–2
                            # counts held a finger that had not reached the head: a slip)
                            if (j == k or self._touching(j, rows[j])) and not held[j]:
                                held[j] = True
                                self.held_until[j] = s.stamp + self.latency + vel[j] * \
                                    self.decel_time
                        hold = True
                        if self.hold_finger < 0:
                            self.hold_finger = k
                        if all(held):
                            return self._stop(s, "ceiling", k)
            if self.phase == CLOSING and self.cfg.threshold_lead > 0.0:
                ahead = self._lead_stop(s, now, flex, dt)
                if ahead >= 0:
                    return self._stop(s, "threshold", ahead)
            step_rad, far, prog = self.cfg.progress_step, self.best_flex, self.progress_t
            for k in range(N_FINGERS):
                if flex[k] >= far[k] + step_rad:
                    far[k], prog[k] = flex[k], s.stamp
            if self.hold_finger >= 0:
                blocked_since = s.stamp - self.latency - self.cfg.progress_time
                if all(held[j]
                       or (touched[j] and flex[j] - self.touch_flex[j] >= self.cfg.max_travel)
                       or prog[j] < blocked_since
                       for j in range(N_FINGERS)):
                    # the fingers that closed on after the others stopped have reached the
                    # head and pressed max_travel into it, or make no more progress toward it
                    # (blocked, or at the end of their travel): the close ends and the cell
                    # lifts with the fingers that pressed. Closing them on to their own
                    # threshold curled one under a head it had met on its flank, where the
                    # pressure rose 8× faster than any sample before showed (104 on a late
                    # hand); waiting for a blocked one ran the close to its timeout (a miss)
                    return self._stop(s, "ceiling", self.hold_finger)
            if self.cfg.threshold_lead > 0.0:  # only the lead reads them: off the hot path else
                ps = self.prev_spt
                for k in range(N_FINGERS):
                    h = self.spt_rises[k]
                    h.append((spt[k] - ps[k]) / dt)
                    if len(h) > window:
                        del h[0]
            prev[0], prev[1], prev[2] = mx[0], mx[1], mx[2]
        else:
            self.prev_max = [mx[0], mx[1], mx[2]]
        if self.cfg.threshold_lead > 0.0:
            ps = self.prev_spt
            ps[0], ps[1], ps[2] = spt[0], spt[1], spt[2]
        self.prev_flex = flex
        self.prev_seq = s.seq
        if s.stamp - self.t0 >= self.cmd.timeout:
            return self._stop(s, "timeout", -1)
        if hold:
            self._set_velocity()
            return SET_VELOCITY
        # --- motion
        if self.phase == NOT_STARTED:
            if self.precurl:
                self.phase = PRECURL
                return SET_POSITION
            return self._start_closing(s)
        if self.phase == PRECURL:
            tol = self.cfg.precurl_tolerance
            reached = abs(s.preshape - self.target_pre) <= tol
            if reached and self.cmd.flex_start is not None:
                f0 = self.cmd.flex_start
                reached = all(abs(f - f0) <= tol for f in flex)
            if reached or s.stamp - self.t0 >= self.cfg.precurl_timeout:
                return self._start_closing(s)
            return NONE
        # CLOSING: a finger that touches drops to the final approach speed; the others close
        # on at full speed to reach the head (slowing them all at the first touch left the
        # farthest finger short of the head in 4 of 10 embedded closes: weak grips, slips)
        changed = False
        fast = self.fast
        contact = None
        for k in range(N_FINGERS):
            if fast[k]:
                if contact is None:
                    contact = s.contact.tolist()
                if self._touching(k, rows[k]) or any(contact[k]):
                    fast[k] = False
                    changed = True
        if changed:
            self._set_velocity()
            return SET_VELOCITY
        return NONE

    def _lead_stop(self, s: TactileSample, now: float | None, flex: list[float],
                   dt: float) -> int:
        """The finger whose threshold stop must be sent now to land on its threshold, or -1.

        Only a finger in its final approach whose slow-down has landed (seen no faster than
        the final speed): at a first touch the rise is the fast approach's, which the slow-down
        already sent is about to end, and leading by it stopped fingers far short. A held
        finger's rise is already in flight (its stop was sent): it stops the hand only when it
        crosses, as before. Several: the one furthest past its threshold, as in a crossing."""
        age = 0.0 if now is None else max(0.0, now - s.stamp)
        spt, ps, thr = self.spt, self.prev_spt, self.thr
        cap = 1.25 * self.final_speed
        lag = self.cfg.threshold_lead * self.command_lag
        best, best_ratio = -1, 0.0
        for k in range(N_FINGERS):
            if self.fast[k] or self.held[k]:
                continue
            v = (flex[k] - self.prev_flex[k]) / dt
            if v > cap:
                continue
            h = self.spt_rises[k]
            rise = ((spt[k] - ps[k]) / dt + sum(h)) / (len(h) + 1)
            if rise <= 0.0:
                continue
            if v < self.velocity[k]:
                v = self.velocity[k]
            lead = age + lag + v * self.decel_time
            r = (spt[k] + rise * lead) / thr[k]
            if r >= 1.0 and r > best_ratio:
                best, best_ratio = k, r
                self.lead = lead
        return best

    def _touching(self, k: int, row: list[float]) -> bool:
        """A sensor of finger k reads ``contact_level`` above where it read at the start.

        TakkTile offsets spread by a few counts (sim: σ 1.5) and each reading by ~1: a sensor
        whose offset sits near the level crossed it on noise alone, and its finger crept to
        the head at the final speed (measured: a thumb slowed at flex 0.36, a weak grip, a
        slip). Its start reading counts as its offset, capped at half the level, so a finger
        already pressing when the close starts still counts as touching."""
        base = self.base[k]
        level = self.cfg.contact_level
        return any(v - b >= level for v, b in zip(row, base, strict=True))

    def _start_closing(self, s: TactileSample) -> int:
        self.phase = CLOSING
        rows = s.pressure.tolist()
        contact = s.contact.tolist()
        self.fast = [not (self._touching(k, rows[k]) or any(contact[k]))
                     for k in range(N_FINGERS)]
        self._set_velocity()
        return SET_VELOCITY

    def _set_velocity(self) -> None:
        f, sl = self.speed, self.final_speed
        fa, h = self.fast, self.held
        self.velocity = (0.0 if h[0] else f if fa[0] else sl, 0.0 if h[1] else f if fa[1] else sl,
                         0.0 if h[2] else f if fa[2] else sl)

    def _stop(self, s: TactileSample, reason: str, finger: int) -> int:
        self.reason = reason
        self.finger = finger
        self.stop_sample = s
        self.stop_spt = list(self.spt)
        self.peak = list(self.spt)
        self.phase = SETTLING
        # the fingers come to rest only after the hand's stop latency: watch that long too
        rest = self.command_lag + max(self.velocity) * 2.0 * self.decel_time
        self.settle_n = self.cfg.settle_samples + math.ceil(rest / self.period - 1e-9)
        if self.settle_n == 0:
            self._finish()
        return STOP

    def _settle(self) -> int:
        spt, peak = self.spt, self.peak
        for k in range(N_FINGERS):
            peak[k] = max(peak[k], spt[k])
        self.settled += 1
        if self.settled >= self.settle_n:
            self._finish()
        return NONE

    # ------------------------------------------------------------------ outside the loop

    def abort(self, reason: str, latest: TactileSample | None) -> bool:
        """End the close because of an outside request; False if it already stopped."""
        if self.phase in (SETTLING, DONE):
            return False
        if latest is None:
            self.fail(DeviceError("hand close stopped before any tactile sample arrived",
                                  device="hand", reason=reason))
            return True
        rows = latest.pressure.tolist()
        significant_pressure_rows(rows, self.spt, self.maxima)
        self._stop(latest, reason, -1)
        return True

    def _finish(self) -> None:
        s = self.stop_sample
        over = np.maximum(np.asarray(self.stop_spt) - np.asarray(self.thr), 0.0)
        self.result = CloseResult(
            reason=self.reason, finger=self.finger, stamp=float(s.stamp), seq=int(s.seq),
            pressure=np.array(s.pressure, dtype=np.float32),
            spt=np.asarray(self.stop_spt, dtype=np.float64),
            flex=np.array(s.flex, dtype=np.float32),
            overshoot=over,
            peak_after_stop=np.asarray(self.peak, dtype=np.float64),
            samples=self.samples,
        )
        self.phase = DONE
        self.done.set()

    def fail(self, err: BaseException) -> None:
        if self.phase != DONE:
            self.error = err
            self.phase = DONE
            self.done.set()

    @property
    def stopped(self) -> bool:
        return self.phase in (SETTLING, DONE)


class Bridge:
    """The hand's edge controller. ``run()`` is the 40 Hz loop; ``close_until`` / ``command`` /
    ``stop`` are called by the node's queryables (or directly, in tests and on the Pi)."""

    def __init__(self, hand: Hand, clock: Clock, config: BridgeConfig | None = None,
                 on_sample: Callable[[TactileSample], None] | None = None,
                 on_result: Callable[[CloseResult], None] | None = None) -> None:
        self.hand = hand
        self.clock = clock
        self.cfg = config or BridgeConfig()
        self.on_sample = on_sample
        self.on_result = on_result
        self.latest: TactileSample | None = None
        # s (bridge clock): the last sample's arrival, or the close's start if later: what the
        # stall watchdog measures from (set by both before it runs)
        self.last_sample_time: float
        self._run: CloseRun | None = None
        # every hand command goes through this lock so an outside stop can never be overtaken
        # by a velocity command the loop decided on just before
        self._lock = asyncio.Lock()
        self._log = log.get("drivers.reflex.bridge")

    @property
    def closing(self) -> bool:
        return self._run is not None and not self._run.stopped

    @property
    def command_lag(self) -> float:
        """s from a command to the hand obeying it: the config's figure, else the backend's."""
        lag = self.cfg.command_lag
        return float(self.hand.command_lag if lag is None else lag)

    @property
    def deceleration(self) -> float:
        """rad/s² at which a finger comes to rest: the config's figure, else the backend's."""
        dec = self.cfg.deceleration
        return float(self.hand.deceleration if dec is None else dec)

    async def run(self) -> None:
        """Read samples forever; decide and act on each before publishing it."""
        failing_since: float | None = None
        failures = 0
        while True:
            delivered = False
            try:
                s = await self.hand.read()
                delivered = True
                # a sample the hand cannot vouch for (NaN, a wrong shape, a sensor far below
                # zero: a blind finger) counts as a failed read: a close stops rather than
                # decide on it
                s.validate()
                low = float(s.pressure.min())
                if low < SENSOR_FLOOR:
                    raise ValueError(f"a sensor reads {low:.0f} counts, far below any offset "
                                     f"({SENSOR_FLOOR:g}): its finger cannot feel; check the "
                                     "hand's sensors and their calibration")
            except asyncio.CancelledError:
                raise
            except Exception as err:
                now = self.clock.now()
                if failing_since is None:
                    failing_since = now
                failures += 1
                if failures == 1 or failures % 40 == 0:  # ~once a second, not 40 lines/s
                    self._log.error("hand_read_failed", error=str(err), failures=failures)
                run = self._run
                if run is not None and not run.stopped:
                    await self._safe_stop()
                    run.fail(DeviceError(f"hand stopped sending samples during a close: {err}",
                                         device="hand"))
                if now - failing_since >= self.cfg.read_fail_limit:
                    raise DeviceError(
                        f"the hand has not delivered a sample for {now - failing_since:.1f} s "
                        f"({failures} failed reads, last: {err}); the bridge gives up so its "
                        "node goes down and is restarted", device="hand") from err
                if not delivered:
                    # a read that failed at once waits a period rather than spin; one that
                    # delivered a sample it could not vouch for already waited for it (and a
                    # sleep on top could aim past the sim clock's hold: drivers/sim/clock.py)
                    await self.clock.sleep(self.hand.period)
                else:
                    await asyncio.sleep(0)  # never spin without letting the loop run
                continue
            if failing_since is not None:
                self._log.info("hand_read_recovered", failures=failures)
                failing_since, failures = None, 0
            self.last_sample_time = self.clock.now()
            self.latest = s
            run = self._run
            if run is not None:
                action = run.step(s, self.last_sample_time)
                s.closing = not run.stopped
                if action != NONE:
                    await self._act(action, run)
                if run.phase == DONE:
                    self._end(run)
            if self.on_sample is not None:
                try:
                    self.on_sample(s)
                except Exception as err:  # publishing must never stop the loop
                    self._log.warning("publish_failed", error=str(err))

    async def _act(self, action: int, run: CloseRun) -> None:
        try:
            async with self._lock:
                if action == STOP:
                    await self.hand.stop()
                elif run.stopped:
                    return  # an outside stop came first: never restart motion
                elif action == SET_VELOCITY:
                    await self.hand.set_velocity(run.velocity)
                elif action == SET_POSITION:
                    await self.hand.set_position(run.target_flex, run.target_pre)
        except Exception as err:
            self._log.error("hand_command_failed", action=action, error=str(err))
            if action != STOP:
                await self._safe_stop()
            run.fail(DeviceError(f"hand command failed during a close: {err}", device="hand"))

    async def _safe_stop(self) -> None:
        try:
            async with self._lock:
                await self.hand.stop()
        except Exception as err:
            self._log.error("hand_stop_failed", error=str(err))

    def _end(self, run: CloseRun) -> None:
        if self._run is run:
            self._run = None
        if run.result is not None and self.on_result is not None:
            try:
                self.on_result(run.result)
            except Exception as err:
                self._log.warning("publish_failed", error=str(err))

    async def close_until(self, cmd: CloseCommand) -> CloseResult:
        """Close until threshold; returns once the fingers have come to rest."""
        if self._run is not None:
            raise CommandRefused("the hand is already closing; stop it first", state="closing",
                                 verb="close")
        if cmd.ceiling > self.cfg.max_ceiling:
            raise CommandRefused(
                f"the close asks for a pressure ceiling of {cmd.ceiling:g} counts, above this "
                f"hand bridge's own maximum of {self.cfg.max_ceiling:g} "
                "(hand.node.max_ceiling): lower [supervisor] pressure_ceiling on the cell PC, "
                "or raise the bridge's limit where it runs if the food allows it",
                state="idle", verb="close", ceiling=float(cmd.ceiling),
                max_ceiling=self.cfg.max_ceiling)
        run = CloseRun(cmd, self.cfg, self.latest, float(self.hand.period), self.command_lag,
                       self.deceleration)
        if run.speed < float(cmd.speed):
            self._log.info("close_speed_capped", asked=float(cmd.speed),
                           speed=round(run.speed, 3), final_speed=round(run.final_speed, 3),
                           latency_ms=round(1000 * run.latency, 1),
                           hint="the hand's stop latency allows no faster first touch within "
                                "hand.node.max_travel")
        self._run = run
        self.last_sample_time = self.clock.now()
        watchdog = asyncio.ensure_future(self._watch_stall(run))
        try:
            await run.done.wait()
        except asyncio.CancelledError:
            # the caller went away: never leave fingers closing unsupervised, and do not keep
            # the hand reserved for a close nobody waits for
            if run.abort("stopped", self.latest):
                await self._safe_stop()
            if self._run is run:
                self._run = None
            raise
        finally:
            await aio.cancel_and_wait([watchdog])
            if self._run is run and run.phase == DONE:
                self._run = None
        if run.error is not None:
            raise run.error
        assert run.result is not None
        self._log.info("close_done", reason=run.result.reason, finger=run.result.finger,
                       seq=run.result.seq, spt=[round(v, 2) for v in run.result.spt.tolist()],
                       lookahead_ms=round(1000 * run.lookahead, 1),
                       lead_ms=round(1000 * run.lead, 1))
        if run.result.reason == "behind":
            self._log.error("bridge_behind", max_lag=round(run.max_lag, 4),
                            limit=self.cfg.max_sample_age,
                            hint="the bridge handled a sample too late to decide on it and "
                                 "stopped the close; give the bridge a host of its own (or "
                                 "lower the sim rate)")
        return run.result

    async def _watch_stall(self, run: CloseRun) -> None:
        period = min(self.cfg.stall_timeout / 2, self.hand.period)
        while run.phase != DONE:
            await self.clock.sleep(period)
            if run.phase == DONE:
                return
            quiet = self.clock.now() - self.last_sample_time
            if quiet >= self.cfg.stall_timeout:
                self._log.error("tactile_stalled", quiet=quiet)
                await self._safe_stop()
                run.fail(DeviceError(
                    f"no tactile sample for {quiet:.3f} s during a close: the hand was stopped; "
                    "check the hand's connection", device="hand", reason="stalled"))
                if self._run is run:
                    self._run = None
                return

    async def stop(self) -> bool:
        """Stop now. An active close ends with reason 'stopped'. True if a close was ended."""
        run = self._run
        ended = run is not None and run.abort("stopped", self.latest)
        await self._stop_hand()
        return ended

    async def _stop_hand(self) -> None:
        """Stop the fingers; a failure raises (to the caller who asked for the stop). The
        loop's own stops use :meth:`_safe_stop`, which logs and never raises."""
        async with self._lock:
            await self.hand.stop()

    async def command(self, cmd: HandCommand) -> Ack:
        if cmd.verb == "stop":
            await self.stop()
        elif cmd.verb == "open":
            await self.stop()  # ends a close in progress before the fingers open
            pre = self.latest.preshape if self.latest is not None else 0.0
            async with self._lock:
                await self.hand.set_position((0.0, 0.0, 0.0), float(pre))
        else:  # preshape
            if self.closing:
                raise CommandRefused("cannot change the preshape while the hand is closing; "
                                     "stop or open it first", state="closing", verb="preshape")
            flex = ((0.0, 0.0, 0.0) if self.latest is None
                    else tuple(float(f) for f in self.latest.flex))
            if cmd.flex is not None:
                flex = (float(cmd.flex),) * 3
            async with self._lock:
                await self.hand.set_position(flex, float(cmd.preshape))  # type: ignore[arg-type]
        return Ack(cmd.verb, float(self.clock.now()))
