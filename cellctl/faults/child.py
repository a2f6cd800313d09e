"""How the fault harness starts its processes: ``python -m cellctl.faults.child [options] --
MODULE ARGS…`` runs ``MODULE.main(ARGS)`` (``cellctl.cli`` is the ``cellctl`` command itself,
exactly as the console script runs it), after two things only a process can do for itself:

- it dies with the harness (``PR_SET_PDEATHSIG``): a harness killed by a timeout leaves no
  supervisor or driver behind on the machine;
- ``--clock-jump-on SIGNAL``: on that signal the process's wall clock (``time.time``,
  ``time.time_ns``) jumps by ``--clock-jump`` seconds, as if an operator or NTP had set it —
  done here because setting the host's clock needs root and would move every process on the
  machine. The monotonic clock (``time.monotonic``), which the cell's timing runs on, is left
  alone, as the kernel leaves it on a real jump.
"""

from __future__ import annotations

import argparse
import ctypes
import importlib
import signal
import sys
import time
from typing import Any

PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the harness cleans up itself
        pass


def install_clock_jump(signum: int, seconds: float) -> None:
    """On ``signum``, every later ``time.time()``/``time.time_ns()`` is ``seconds`` off."""
    offset = [0.0]
    real_time, real_time_ns = time.time, time.time_ns

    def fake_time() -> float:
        return real_time() + offset[0]

    def fake_time_ns() -> int:
        return real_time_ns() + int(offset[0] * 1e9)

    def jump(_sig: int, _frame: Any) -> None:
        offset[0] += seconds
        sys.stderr.write(f"clock-jump: wall clock moved by {seconds:+.0f} s\n")
        sys.stderr.flush()

    time.time = fake_time
    time.time_ns = fake_time_ns
    signal.signal(signum, jump)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        sys.exit("usage: python -m cellctl.faults.child [--clock-jump S --clock-jump-on SIG] "
                 "-- MODULE ARGS...")
    split = argv.index("--")
    ap = argparse.ArgumentParser(prog="python -m cellctl.faults.child")
    ap.add_argument("--clock-jump", type=float, default=0.0)
    ap.add_argument("--clock-jump-on", default="SIGUSR1")
    opts = ap.parse_args(argv[:split])
    module, *args = argv[split + 1:]
    die_with_parent()
    if opts.clock_jump:
        install_clock_jump(int(getattr(signal, opts.clock_jump_on)), opts.clock_jump)
    mod = importlib.import_module(module)
    sys.argv = [module, *args]
    return int(mod.main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
