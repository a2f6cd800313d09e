"""Does a change to the bridge's close keep its behaviour? ``CloseRun`` of a git revision against
the working tree's, on random closes fed the same samples.

    python -m bench.bridge_equivalence                  # against main, 20,000 closes
    python -m bench.bridge_equivalence --base HEAD~3 --closes 2000

For a simplification meant to change nothing (issue 15 made several to drop dead stores). Each
close draws a config (threshold lead on or off, rise window, sample age, progress rule, settle
samples), a hand (period, command lag, deceleration finite or not), a command (thresholds, a
ceiling at 100 or just above them, pre-curl or not) and samples: integer or fractional counts
rising as each finger passes its contact point, saturated and zeroed sensors, sequence gaps and
repeats, ages up to past ``max_sample_age``, an abort at a random sample. The fingers follow the
velocities the base revision commands. Every step's action and the hand's observable state
(velocity, held fingers, samples, reason, the logged lead, look-ahead and lag) must be equal, and
so must the result (every field, dtypes included) or the error's message. Exit 1 at the first
difference, naming the close's seed and the sample.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import random
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path
from types import ModuleType

import numpy as np

import drivers.reflex.bridge as head
from drivers.messages import CloseCommand, TactileSample

ROOT = Path(__file__).resolve().parent.parent
BRIDGE = "drivers/reflex/bridge.py"
# the hand's state a step may change that the bridge acts on or logs
WATCHED = ("velocity", "held", "samples", "reason", "lead", "lookahead", "max_lag")


def load_base(rev: str, tmp: Path) -> ModuleType:
    try:
        src = subprocess.run(["git", "show", f"{rev}:{BRIDGE}"], cwd=ROOT, check=True,
                             capture_output=True, text=True).stdout
    except subprocess.CalledProcessError as err:
        raise SystemExit(f"bench.bridge_equivalence: git show {rev}:{BRIDGE} failed "
                         f"({err.stderr.strip()}); give a revision of this repository") from err
    return load_source(src, tmp)


def load_source(src: str, tmp: Path) -> ModuleType:
    """The bridge module from the text of a bridge.py."""
    path = tmp / "base_bridge.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("base_bridge", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["base_bridge"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def one_close(seed: int, base: ModuleType) -> str:
    """One random close through both; its outcome, or AssertionError naming the difference."""
    rnd = random.Random(seed)
    kw = dict(threshold_lead=rnd.choice([0.0, 0.0, 0.75, 1.0]), rise_window=rnd.randint(1, 4),
              max_sample_age=rnd.choice([1 / 32, 0.05]), progress_step=rnd.choice([1 / 64, 0.01]),
              progress_time=rnd.choice([1 / 8, 0.1]), settle_samples=rnd.randint(0, 4),
              contact_level=rnd.choice([5.0, 3.0]), max_travel=rnd.choice([0.1, 0.2]),
              precurl_timeout=rnd.choice([0.25, 1.5]))
    period = rnd.choice([1 / 32, 0.025])
    lag = rnd.choice([0.0, 0.05, 1 / 8, 0.13])
    dec = rnd.choice([math.inf, 5.0, 20.0])
    thr = np.array([rnd.uniform(15, 90) for _ in range(3)])
    ceil = rnd.choice([100.0, float(math.ceil(thr.max()) + rnd.randint(1, 10))])
    cmd = CloseCommand(thresholds=thr, ceiling=ceil, timeout=rnd.choice([1.0, 5.0]),
                       speed=rnd.choice([0.5, 1.5]), final_speed=rnd.choice([0.1, 0.3]),
                       flex_start=rnd.choice([None, None, 0.3]), preshape=rnd.choice([None, 0.4]))
    contact_at = [rnd.uniform(0.0, 1.0) for _ in range(3)]
    stiff = [rnd.uniform(50, 900) for _ in range(3)]
    offs = np.array([[rnd.gauss(0, 2) for _ in range(9)] for _ in range(3)])
    flex = np.array([rnd.choice([0.0, 0.3, 0.05]) for _ in range(3)])
    whole = rnd.random() < 0.5

    def sample(seq: int) -> TactileSample:
        p = offs.copy()
        for k in range(3):
            d = flex[k] - contact_at[k]
            if d > 0:
                p[k, rnd.randrange(9)] += stiff[k] * d * (1 + d)
                p[k] += np.array([max(0.0, stiff[k] * d * rnd.uniform(0, 1)) for _ in range(9)])
            if rnd.random() < 0.02:
                p[k, rnd.randrange(9)] = rnd.choice([127.0, 100.0, ceil, float(thr[k])])
            if rnd.random() < 0.01:
                p[k] = 0.0
        if whole:
            p = np.round(p)
        return TactileSample(stamp=seq * period, seq=seq, pressure=p.astype(np.float32),
                             contact=p > 10.0, flex=flex.astype(np.float32), preshape=0.4)

    latest = sample(0) if rnd.random() < 0.5 else None
    a = base.CloseRun(cmd, base.BridgeConfig(**kw), latest, period, lag, dec)
    b = head.CloseRun(cmd, head.BridgeConfig(**kw), latest, period, lag, dec)
    seq, abort_at = 0, rnd.randint(0, 200)
    for i in range(rnd.randint(1, 160)):
        if i == abort_at:
            assert a.abort("stopped", latest) == b.abort("stopped", latest), f"abort at {i}"
        r = rnd.random()
        seq += 1 if r < 0.9 else 0 if r < 0.93 else -1 if r < 0.95 else rnd.randint(2, 4)
        s = sample(seq)
        age = (rnd.uniform(0, 0.06) if rnd.random() < 0.01
               else rnd.choice([0.0, rnd.uniform(0, 0.03)]))
        now = None if rnd.random() < 0.2 else s.stamp + age
        got_a, got_b = a.step(s, now), b.step(s, now)
        assert got_a == got_b, f"sample {i}: action {got_a} vs {got_b}"
        for name in WATCHED:
            va, vb = getattr(a, name), getattr(b, name)
            # a close aborted before any sample fails (an error, no result): its reason is
            # read by nothing
            assert va == vb or (name == "reason" and a.error is not None), \
                f"sample {i}: {name} {va!r} vs {vb!r}"
        latest = s
        if a.phase == base.PRECURL and cmd.flex_start is not None:
            flex = flex + np.clip(cmd.flex_start - flex, -0.05, 0.05)
        elif a.phase == base.CLOSING and rnd.random() > 0.05:
            flex = flex + np.array(a.velocity) * period * rnd.uniform(0.5, 1.5)
        if a.phase == base.DONE:
            break
    if a.phase != base.DONE and rnd.random() < 0.5:
        assert a.abort("stopped", latest) == b.abort("stopped", latest), "final abort"
    assert (a.error is None) == (b.error is None) and str(a.error) == str(b.error), "error"
    assert (a.result is None) == (b.result is None), "result"
    if a.result is None:
        return "error" if a.error is not None else "open"
    for f in ("reason", "finger", "stamp", "seq", "samples"):
        assert getattr(a.result, f) == getattr(b.result, f), f"result.{f}"
    for f in ("pressure", "spt", "flex", "overshoot", "peak_after_stop"):
        x, y = getattr(a.result, f), getattr(b.result, f)
        assert x.dtype == y.dtype and np.array_equal(x, y), f"result.{f}"
    return a.result.reason + ("+lead" if a.lead > 0 else "") + (
        "+held" if any(a.held) else "")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base", default="main", help="the git revision to compare with")
    ap.add_argument("--closes", type=int, default=20000)
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        base = load_base(a.base, Path(tmp))
        outcomes: Counter[str] = Counter()
        for seed in range(a.closes):
            try:
                outcomes[one_close(seed, base)] += 1
            except AssertionError as err:
                print(f"[bridge_equivalence] close {seed} differs from {a.base}'s: {err}")
                return 1
    print(f"[bridge_equivalence] {a.closes} closes identical to {a.base}'s: "
          + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
