"""ReFlex bridge speed: per-sample processing time and stop latency.

Run: ``.venv/bin/python bench/bench_bridge.py [--samples N --reps R --closes C]``.

1. Per-sample decision time of the bridge (``CloseRun.step``: significant pressure of 3 fingers,
   threshold, hard ceiling, stale-sample check, predictive ceiling over the stop latency,
   contact → final speed) against a baseline measured in the same run: the straightforward
   numpy version of the same decision, which calls the shared ``significant_pressure`` and
   allocates a handful of small arrays per sample. Also shown: the wire encoding of the sample
   for ``hand/tactile`` (done after the decision, off the stop path).
2. Stop latency: closes run through the real ``Bridge`` loop over a scripted hand; from the
   moment the sample that crossed the threshold is handed to the bridge to the moment
   ``hand.stop()`` is called on the backend, in samples (must be 0) and microseconds.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import statistics
import time

import numpy as np

from cellctl.core import log
from cellctl.core.clock import FakeClock
from drivers.base import Hand
from drivers.messages import CloseCommand, TactileSample
from drivers.reflex.bridge import Bridge, BridgeConfig, CloseRun
from drivers.reflex.tactile import significant_pressure

PATTERN = np.array([0.35, 0.6, 0.9, 1.0, 0.8, 0.3, 0.5, 0.7, 0.4], np.float32)


def make_samples(n: int, seed: int) -> list[TactileSample]:
    """A plausible close: noise, then the three fingers pressing at different rates."""
    rng = np.random.default_rng(seed)
    rates = rng.uniform(0.3, 1.2, 3)
    starts = rng.integers(5, 30, 3)
    out = []
    for i in range(n):
        p = rng.normal(0.0, 1.5, (3, 9))
        for k in range(3):
            p[k] += max(0, i - starts[k]) * rates[k] * PATTERN
        p32 = np.clip(p, -10, 127).astype(np.float32)
        out.append(TactileSample(stamp=i * 0.025, seq=i, pressure=p32, contact=p32 > 4.0,
                                 flex=np.full(3, 0.01 * i, np.float32)))
    return out


class NaiveRun:
    """Baseline: the same decision written the obvious numpy way (allocates per sample):
    hard ceiling, threshold, stale sample, predictive ceiling over the stop latency at the
    steepest of the last rises, contact against each sensor's start reading."""

    def __init__(self, cmd: CloseCommand, cfg: BridgeConfig, period: float = 0.025) -> None:
        self.thr = np.asarray(cmd.thresholds, float)
        self.ceiling = min(cmd.ceiling, cfg.saturation)
        self.cfg = cfg
        self.period = period
        self.latency = period + cfg.max_sample_age
        self.prev: np.ndarray | None = None
        self.prev_seq = 0
        self.rises: list[np.ndarray] = []
        self.base: np.ndarray | None = None
        self.fast = np.ones(3, bool)

    def step(self, s: TactileSample, now: float | None = None) -> int:
        p = np.asarray(s.pressure, float)
        if self.base is None:
            self.base = np.minimum(p, 0.5 * self.cfg.contact_level)
        spt = significant_pressure(p)
        mx = p.max(axis=1)
        if np.any(mx >= self.ceiling) or np.any(spt >= self.thr):
            return 1
        if now is not None and now - s.stamp > self.cfg.max_sample_age:
            return 1
        if self.prev is not None:
            self.rises = [*self.rises[-(self.cfg.rise_window - 1):],
                          (mx - self.prev) / (max(s.seq - self.prev_seq, 1) * self.period)]
            rate = np.max(self.rises, axis=0)
            if np.any((rate > 0) & (mx + self.cfg.rise_margin * rate * self.latency
                                    >= self.ceiling)):
                return 1
        self.prev, self.prev_seq = mx, s.seq
        contact = np.any(p - self.base >= self.cfg.contact_level, axis=1) | s.contact.any(axis=1)
        newly = self.fast & contact
        if newly.any():
            self.fast &= ~contact
            return 2
        return 0


def percentiles(xs: list[float]) -> tuple[float, float]:
    q = statistics.quantiles(xs, n=100, method="inclusive")
    return q[49], q[98]


def bench_step(samples: list[TactileSample], reps: int) -> dict[str, tuple[float, float]]:
    # thresholds out of reach so every sample runs the full decision (worst case: no early out)
    cmd = CloseCommand(thresholds=np.array([1e3, 1e3, 1e3]), ceiling=1e4, timeout=60.0)
    cfg = BridgeConfig(saturation=1e9, max_ceiling=1e4)
    times: dict[str, list[float]] = {"bridge": [], "naive numpy": [], "encode": []}
    for _ in range(reps):
        run = CloseRun(cmd, cfg, None, 0.025, 0.0, math.inf)  # the sim hand's figures
        naive = NaiveRun(cmd, cfg)
        pc = time.perf_counter_ns
        for s in samples:
            t0 = pc()
            run.step(s, s.stamp)
            t1 = pc()
            naive.step(s, s.stamp)
            t2 = pc()
            s.encode()
            t3 = pc()
            times["bridge"].append((t1 - t0) / 1e3)
            times["naive numpy"].append((t2 - t1) / 1e3)
            times["encode"].append((t3 - t2) / 1e3)
    return {k: percentiles(v) for k, v in times.items()}


class TimedHand(Hand):
    """Scripted samples; records when each is handed over and when stop() arrives. Its
    commands change nothing it reports: no stop latency of its own."""

    command_lag = 0.0
    deceleration = math.inf

    def __init__(self, samples: list[TactileSample]) -> None:
        self.samples = samples
        self.i = 0
        self.read_ns: list[int] = []
        self.stop_ns: int | None = None
        self.stop_after: int | None = None

    async def read(self) -> TactileSample:
        await asyncio.sleep(0)
        if self.i >= len(self.samples):
            await asyncio.Event().wait()
        s = self.samples[self.i]
        self.i += 1
        self.read_ns.append(time.perf_counter_ns())
        return s

    async def set_velocity(self, flex_velocity: tuple[float, float, float]) -> None:
        pass

    async def set_position(self, flex: tuple[float, float, float], preshape: float) -> None:
        pass

    async def stop(self) -> None:
        if self.stop_ns is None:
            self.stop_ns = time.perf_counter_ns()
            self.stop_after = self.i - 1


async def bench_latency(closes: int, seed: int) -> tuple[list[float], list[int]]:
    rng = np.random.default_rng(seed)
    lat_us: list[float] = []
    lat_samples: list[int] = []
    for c in range(closes):
        samples = make_samples(120, seed + c)
        thr = rng.uniform(15, 45, 3)
        crossing = next(i for i, s in enumerate(samples)
                        if np.any(significant_pressure(s.pressure) >= thr))
        hand = TimedHand(samples)
        bridge = Bridge(hand, FakeClock(), BridgeConfig(settle_samples=2),
                        on_sample=lambda s: None)
        task = asyncio.create_task(bridge.close_until(
            CloseCommand(thresholds=thr, ceiling=100.0, timeout=10.0)))
        await asyncio.sleep(0)
        loop = asyncio.create_task(bridge.run())
        res = await task
        loop.cancel()
        if res.reason != "threshold":
            continue  # a predictive-ceiling stop: not a threshold crossing
        assert hand.stop_ns is not None and hand.stop_after is not None
        lat_samples.append(hand.stop_after - crossing)
        lat_us.append((hand.stop_ns - hand.read_ns[crossing]) / 1e3)
    return lat_us, lat_samples


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--closes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    log.configure("warning")  # the bridge logs every close at info
    samples = make_samples(a.samples, a.seed)
    res = bench_step(samples, a.reps)
    print(f"per-sample decision time over {a.samples * a.reps} samples (µs, p50 / p99):")
    for k, (p50, p99) in res.items():
        print(f"  {k:12s} {p50:7.2f} / {p99:7.2f}")
    b50, b99 = res["bridge"]
    n50, n99 = res["naive numpy"]
    print(f"  speed-up of the bridge over the numpy baseline: p50 ×{n50 / b50:.2f}, "
          f"p99 ×{n99 / b99:.2f}")
    print(f"  budget at 40 Hz: 25000 µs; bridge p99 uses {100 * b99 / 25000:.3f} %")
    lat_us, lat_samples = asyncio.run(bench_latency(a.closes, a.seed))
    p50, p99 = percentiles(lat_us)
    print(f"stop latency over {len(lat_us)} threshold closes: crossing sample → hand.stop() "
          f"p50 {p50:.1f} µs, p99 {p99:.1f} µs, max {max(lat_us):.1f} µs")
    print(f"  in samples: max {max(lat_samples)} (0 = stopped in the crossing sample), "
          f"all zero: {all(x == 0 for x in lat_samples)}")


if __name__ == "__main__":
    main()
