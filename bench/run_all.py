"""Every speed figure of the project in one command, each as a ratio against a baseline that
is measured in the same run (this machine is shared and noisy: absolute times drift, ratios
measured side by side hold better).

Run: ``.venv/bin/python bench/run_all.py [--quick] [--out FILE]``. Each benchmark runs in its
own process, one after the other (never in parallel, so they do not disturb each other).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

BENCHES: list[tuple[str, list[str], list[str]]] = [
    # (script, full args, --quick args)
    ("bench_features.py", ["--independent", "12"],
     ["--scenes", "10", "--rounds", "5", "--independent", "4"]),
    ("bench_policy.py", [], ["--demos", "200", "--naive-demos", "100"]),
    ("bench_bridge.py", [], ["--samples", "200", "--reps", "3", "--closes", "50"]),
    ("bench_supervisor.py", [], ["--cycles", "8"]),
    ("bench_embedded.py", [], ["--rates", "2", "5", "--cycles", "3"]),
    ("bench_live.py", [], ["--cycles", "10", "--rounds", "1"]),
    ("bench_priority.py", [], ["--seconds", "2", "--rounds", "1"]),
    ("bench_faults.py", [], ["--cycles", "20", "--clean", "10"]),
    ("bench_sim_cycle.py", [], ["--cycles", "4"]),
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller runs (a minute or two)")
    ap.add_argument("--out", type=Path, help="also write the combined report here")
    args = ap.parse_args()
    report: list[str] = []
    failed = 0
    for script, full, quick in BENCHES:
        cmd = [sys.executable, str(HERE / script), *(quick if args.quick else full)]
        t0 = time.monotonic()
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        took = time.monotonic() - t0
        head = f"== {script} ({took:.0f} s){'' if proc.returncode == 0 else ' FAILED'}"
        print(head, flush=True)
        print(proc.stdout.rstrip(), flush=True)
        if proc.returncode != 0:
            failed += 1
            print(proc.stderr.rstrip()[-2000:], file=sys.stderr)
        report += [head, proc.stdout.rstrip(), ""]
    if args.out:
        args.out.write_text("\n".join(report) + "\n")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
