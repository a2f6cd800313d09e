"""Mutation testing of the safety- and correctness-critical modules (issue 15).

    python -m bench.mutation                      # every module below, report under runs/mutation
    python -m bench.mutation --module bridge      # one module (repeatable)
    python -m bench.mutation --list               # the modules, their files and tests
    python -m bench.mutation --rerun-survivors runs/mutation/mutation.json --module bridge
                                                  # an earlier run's survivors, current tests
    python -m bench.mutation --resume runs/mutation/work/bridge --module bridge
                                                  # finish a run cut short by --timeout

Needs the ``mutation`` extra (``pip install -e '.[mutation,test]'``). Not part of the default
test run: a mutant is a copy of the code with one small change, and each one runs the tests
that exercise it.

Two kinds of mutant, because mutmut only mutates function bodies (it swaps each function for a
trampoline; a class body or a module constant is not a function):

- **mutmut** (3.x) mutates every function body of the module's files. Each module runs in a
  scratch copy of the project (``<out>/work/<module>``; tracked and untracked-but-not-ignored
  files, so a fresh clone runs as is) whose ``[tool.mutmut]`` names only that module's files and
  its tests. mutmut records once which of those tests call which function, then runs for each
  mutant only the tests that reach it (``-x``), in forked workers (``--jobs``).
- **declarations**: hand-written single-line mutants of what lives outside functions — the
  machine's transition declarations, the shipped defaults of the consistency filter and of the
  bridge — applied one at a time to the scratch copy; the module's tests must fail on each.
  They include the survivors that issue 15 found by hand.

A survivor that only changes the wording of an operator-facing message (a string literal with a
space in it) is listed apart: tests check that an error names its field or device, not its
prose. Every other survivor is listed with the reason it is harmless, from ``EXPLAINED`` below,
or as unexplained. The report: ``<out>/mutation.json`` and ``<out>/mutation.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Module:
    files: tuple[str, ...]  # what mutmut mutates (function bodies)
    tests: tuple[str, ...]  # the tests that guard it (mutmut picks, per mutant, those reaching it)
    # mutmut mutant-name globs to run (empty: every mutant of the files); for a module of which
    # only some functions are safety-critical
    names: tuple[str, ...] = ()
    # mutmut forks its workers from a process that ran the tests: with real zenoh sessions in
    # them, fork from a clean server instead
    forkserver: bool = False


MODULES: dict[str, Module] = {
    # the edge stop: threshold, ceiling, stop/motion guard, stall, lag lookahead
    "bridge": Module(("drivers/reflex/bridge.py",),
                     ("tests/drivers/test_bridge.py", "tests/drivers/test_bridge_boundaries.py",
                      "tests/drivers/test_bridge_prediction.py",
                      "tests/drivers/test_bridge_loop.py",
                      "tests/drivers/test_bridge_per_finger.py",
                      "tests/drivers/test_bridge_blocked.py",
                      "tests/drivers/test_bridge_lead.py",
                      "tests/drivers/test_bridge_lead_bounds.py")),
    # the supervisor's second line and the frozen-stream watchdog
    "tactile": Module(("cellctl/supervisor/tactile.py",),
                      ("tests/cellctl/test_tactile_watch.py", "tests/cellctl/test_supervisor.py",
                       "tests/cellctl/test_supervisor_safety.py")),
    # the machine's guards, bookkeeping and derived state groups
    "machine": Module(("cellctl/machine.py",),
                      ("tests/cellctl/test_machine.py", "tests/cellctl/test_supervisor_safety.py")),
    # the supervisor's safety paths: abort, faults, device loss, halting motion, refusals
    "supervisor": Module(
        ("cellctl/supervisor/runner.py",),
        ("tests/cellctl/test_supervisor.py", "tests/cellctl/test_supervisor_safety.py",
         "tests/cellctl/test_supervisor_races.py", "tests/cellctl/test_supervisor_halt.py"),
        names=tuple(f"cellctl.supervisor.runner.xǁSupervisorǁ{f}__mutmut_*" for f in (
            "start", "stop", "abort", "reset", "_fault", "_record_fault", "_device_changed",
            "_halt_motion", "_second_line_stop", "_bounded"))),
    # the consistency filter (eq. 3 and the residual filter) and its options' validation
    "consistency": Module(("policies/consistency.py",),
                          ("tests/policies/test_consistency.py",
                           "tests/policies/test_consistency_defaults.py",
                           "tests/policies/test_consistency_parts.py",
                           # the scalers and the approximate cross-fit are exercised there
                           "tests/policies/test_scale.py"),
                          # the stats run leaves BLAS/OpenMP and joblib threads behind: a fork
                          # of it deadlocked (a futex, 0 CPU, until mutmut's 6 min timeout)
                          forkserver=True),
    # grouped cross-validation folds and the grouped subsample
    "folds": Module(("policies/svr.py",),
                    ("tests/policies/test_svr.py", "tests/policies/test_folds.py"),
                    names=("policies.svr.x_grouped_folds__mutmut_*",
                           "policies.svr.x_grouped_subsample__mutmut_*")),
    # the model file's checks
    "artifact": Module(("policies/artifact.py",),
                       ("tests/policies/test_artifact.py",
                        "tests/policies/test_artifact_checks.py")),
    # operator command validation (the ctl verbs' payloads)
    "commands": Module(
        ("cellctl/commands.py",),
        ("tests/cellctl/test_command_validation.py", "tests/cellctl/test_commands.py"),
        names=tuple(f"cellctl.commands.{f}__mutmut_*" for f in (
            "x_parse_request", "x_sender_of", "x_identity_of", "xǁCommandReplyǁfrom_json",
            "xǁCommandServerǁhandle")),
        forkserver=True),
}


@dataclass(frozen=True)
class Declaration:
    module: str
    file: str
    old: str  # must occur exactly once in the file
    new: str
    what: str


DECLARATIONS: tuple[Declaration, ...] = (
    # issue 15: abort tested from only 5 of 11 states; the mutant refuses abort while closing
    Declaration("machine", "cellctl/machine.py",
                'abort = aborted.from_.any(unless="is_aborted")',
                'abort = (idle.to(aborted) | capture.to(aborted) | approach.to(aborted)\n'
                '             | stopping.to(aborted) | fault.to(aborted))',
                "abort declared only from the 5 states the old table tested"),
    Declaration("machine", "cellctl/machine.py",
                'fail = fault.from_.any(unless="is_resting")',
                'fail = (capture.to(fault) | approach.to(fault) | stopping.to(fault))',
                "fail declared only from the motion-free states the old table tested"),
    Declaration("machine", "cellctl/machine.py",
                "missed = close_until_threshold.to(verify)",
                "missed = close_until_threshold.to(lift)",
                "a missed close lifts (nothing held) instead of counting the failure"),
    Declaration("machine", "cellctl/machine.py",
                "| verify.to(stopping, cond=\"stop_requested\")\n"
                "                | verify.to(capture, cond=\"more_cycles\")",
                "| verify.to(capture, cond=\"more_cycles\")\n"
                "                | verify.to(stopping, cond=\"stop_requested\")",
                "a requested stop no longer ends the cycle while cycles are left"),
    Declaration("machine", "cellctl/machine.py",
                "empty = capture.to(stopping) | predict.to(stopping)",
                "empty = capture.to(stopping) | predict.to(capture)",
                "nothing in the pick area during predict loops instead of stopping"),
    Declaration("machine", "cellctl/machine.py",
                "start = capture.from_(idle, fault, aborted, cond=\"devices_ready\")",
                "start = capture.from_(idle, fault, aborted)",
                "start without every device present"),
    Declaration("machine", "cellctl/machine.py",
                "| approach.to.itself(internal=True) | close_until_threshold.to.itself"
                "(internal=True)",
                "| approach.to(stopping) | close_until_threshold.to.itself(internal=True)",
                "stop during the approach goes straight to stopping (a held lettuce or a "
                "moving arm left mid-way)"),
    # issue 15: the one-class SVMs' ν defaults swapped (recall 0.94 → 0.53 unnoticed)
    Declaration("consistency", "policies/consistency.py", "", "",
                "the two one-class SVMs' ν defaults swapped (the pair is read off the file)"),
    # the bridge's shipped limits
    Declaration("bridge", "drivers/reflex/bridge.py",
                "    max_ceiling: float = 100.0", "    max_ceiling: float = 120.0",
                "the bridge accepts a ceiling above 100 counts"),
    Declaration("bridge", "drivers/reflex/bridge.py",
                "    max_sample_age: float = 0.05", "    max_sample_age: float = 0.5",
                "a bridge 0.5 s behind still decides on its samples"),
    Declaration("bridge", "drivers/reflex/bridge.py",
                "    rise_margin: float = 1.25", "    rise_margin: float = 1.0",
                "no margin on the predicted rise"),
    Declaration("bridge", "drivers/reflex/bridge.py",
                "    free_margin: float = 2.0", "    free_margin: float = 1.25",
                "no extra caution while a free finger still closes"),
    Declaration("bridge", "drivers/reflex/bridge.py",
                "    max_travel: float = 0.1", "    max_travel: float = 0.5",
                "no cap on the first-touch speed"),
    Declaration("bridge", "drivers/reflex/bridge.py",
                "    stall_timeout: float = 0.2", "    stall_timeout: float = 2.0",
                "a silent hand keeps closing for 2 s"),
)


# Survivors that are harmless, by the text of the mutated line (a regular expression on the
# "+" line of the diff) within a function: (module, function glob, regex, why).
EXPLAINED: tuple[tuple[str, str, str, str], ...] = (
    ("tactile", "SecondLineWatch.check",
     r"np\.asarray\((spt|self\.thresholds), (None)?\)",
     "equivalent: without the float dtype the subtraction still promotes to float, and the "
     "comparison with 0 is the same"),
    ("tactile", "SecondLineWatch.check", r'^\+\s+reason = None$',
     "equivalent: the reason is only tested for truth, and None is as false as \"\""),
    ("machine", "CellMachine.__init__", r"self\.stop_is_requested = (None|True)",
     "equivalent: activating the machine enters idle, whose on_enter_idle clears the flag "
     "before anything reads it"),
    ("commands", "sender_of", r'raw\.decode\("UTF-8"',
     "equivalent: codec names are case-insensitive"),
    ("commands", "sender_of", r"contextlib\.suppress\(None\):\n?$|suppress\(None\)",
     "equivalent for the JSON branch: the outer suppress(Exception) catches the ValueError and "
     "the claim falls through to the request's sender just the same"),
    ("commands", "CommandServer.handle", r'level = "info" if \(reply\.ok\)',
     "log only: the level the command is logged at"),
    ("commands", "CommandServer.handle",
     r"^\+\s+(verb=None, state=before|verb=verb, state=None|state=before|verb=verb, )\)$",
     "unobservable: a refusal reaches the caller as its message and class; its context "
     "fields are not in the reply"),
    ("commands", "identity_of", r'verb=verb, (state=None|state="XX\?XX"|)\)$',
     "unobservable: the server answers a refusal with its message and class; the refusal's "
     "state field (\"?\": a bad key says nothing of the cell) is not in the reply"),
    ("commands", "CommandServer.handle", r'event\.pop\("status", \)',
     "equivalent: asdict(reply) always has a status key, so a pop without a default never "
     "raises"),
    ("supervisor", "Supervisor.*", r'sender: str = "(XXunknownXX|UNKNOWN)"',
     "unused default: the command server always passes the sender"),
    ("supervisor", "Supervisor._second_line_stop",
     r'self\.call\((None|"XXhandXX"|"HAND"), self\.hand\.stop',
     "log only: with the deadline given, the device name only labels a timeout's message, "
     "which the second line logs (stop_failed) before it faults the cell"),
    ("supervisor", "Supervisor.stop", r'self\.state == "stopping" or self\._phase_state',
     "equivalent: right after a stop the state is stopping exactly when the phase was capture "
     "or predict (the machine's only stop transitions into stopping)"),
    ("supervisor", "Supervisor.*",
     r"_record_fault\(err, None\)$|_device_gone\(device, phase and self\.state\)",
     "equivalent but for a race: the phase the runner names is the machine's state when it "
     "faults (a phase's DeviceTimeout is the only fault that reaches the device-gone rewrite), "
     "unless an operator's stop moves capture or predict to stopping in the one event-loop "
     "step between the phase failing and the runner resuming; the record then names stopping "
     "instead of the phase (a stop any sooner cancels the phase: no fault)"),
    ("supervisor", "Supervisor._device_changed", r"if not alive or self\.state in ACTIVE_STATES",
     "equivalent: a device can come back during a cycle only after it went away in it (a cycle "
     "starts only with every device present); that loss faulted the cell before the presence "
     "task, which awaits its listeners in order, reports the return, or found the cell already "
     "halting, and a fault while halting returns at once"),
    ("supervisor", "Supervisor.start", r'self\._send\("start", (expect=None)?\)$',
     "equivalent: nothing moves the machine between start's last state check and its "
     "transition: the lock it takes is held across a yield only by a transition that has "
     "already switched the state (python-statemachine switches it before awaiting the "
     "listeners; test_a_start_from_fault_overtaken_by_an_abort_while_the_arm_resets_is_refused "
     "covers the one wait in between, the arm's reset)"),
    ("artifact", "write_model",
     r"indent=(None|3)|fh, sort_keys=True|indent=2, default=|sort_keys=(None|False)",
     "layout only: json.load reads the files the same; indentation and key order change how "
     "they look, and the checksums are taken over the bytes written, so they still match (a "
     "model is written by this one function: the order of its keys is fixed either way)"),
    ("artifact", "write_model", r'open\(tmp / (name|CHECKSUMS), "w", (encoding="UTF-8")?\)',
     "equivalent: json.dump writes ASCII only (ensure_ascii), the same bytes in any encoding; "
     "codec names are case-insensitive"),
    ("artifact", "_sha256", r"fh\.read\(None\)",
     "equivalent: the file read whole gives the same digest (the 1 MiB chunks only bound the "
     "memory it takes)"),
    ("artifact", "read_model", r'allow_pickle=None|"model\.npz", \) as z',
     "equivalent: numpy's own default is allow_pickle=False (an object array is refused: "
     "test_pickled_arrays_and_wrong_format_are_refused)"),
    ("artifact", "read_model", r'not in "XXfiXX"',
     "equivalent: no numpy dtype kind is X, so the test is the same"),
    ("artifact", "read_model", r'"report\.json"\)\.read_text\(encoding=None\)',
     "equivalent: the writer writes ASCII only (json.dump's ensure_ascii), read alike in any "
     "locale"),
    ("artifact", "write_model", r"shutil\.rmtree\(old, (ignore_errors=(None|False))?\)",
     "harmless: the previous model is removed after the new one is in place and synced; a "
     "removal that fails (only if someone changed its permissions meanwhile) raises instead "
     "of leaving the copy behind, the new model standing either way"),
    ("bridge", "CloseRun.__init__", r"self\.(spt|maxima) = \[1\.0\]",
     "equivalent: overwritten before anything reads it (each sample's significant pressures "
     "and maxima are computed into these lists in place, the first before any decision, and "
     "an abort computes them from its last sample before its stop copies them)"),
    ("bridge", "CloseRun.step", r"hard = -2|best = -2|free = None|yielding = None|changed = None",
     "equivalent: any index below 0 is 'none'; the flags are only tested for truth"),
    ("bridge", "CloseRun.step", r"if vel\[k\] >= v:",
     "equivalent: at equal speeds either one is taken"),
    ("bridge", "CloseRun._lead_stop", r"if v <= self\.velocity\[k\]:",
     "equivalent: at equal speeds either one is taken"),
    ("bridge", "CloseRun.step", r"if age >= self\.max_lag:",
     "equivalent: the running maximum is the same whether ties replace it"),
    ("bridge", "CloseRun.step", r"steps if steps > 1 else 1",
     "equivalent: a one-step gap is one period either way"),
    ("bridge", "CloseRun.__init__",
     r"self\.(held_until = \[1\.0\]|touch_flex = \[1\.0\]|hold_finger = -2"
     r"|progress_t = \[1\.0\]|prev_spt = \[1\.0\])",
     "equivalent: set before anything reads them (a finger's hold time when it is held and "
     "read only while it is; its flex at its first touch, read only once it touched; each "
     "finger's progress time on the second sample, before the block check reads it, and its "
     "last significant pressure on the first, before the lead reads it from the second on); "
     "any hold_finger below 0 is 'none'"),
    ("bridge", "CloseRun.__init__", r"self\.(lead|lookahead) = 1\.0",
     "log only: the lead and the look-ahead go only to close_done's lead_ms and "
     "lookahead_ms (a lead stop sets the one, a ceiling prediction the other)"),
    ("bridge", "CloseRun.step", r"if self\.cfg\.threshold_lead >= 0\.0:",
     "equivalent: with the lead off (0; the config refuses a negative share) nothing reads "
     "the significant pressures' last values and rises; keeping them then costs only the time "
     "the guard saves on every sample"),
    ("bridge", "CloseRun.step", r"hold = None",
     "equivalent: the flag is only tested for truth"),
    ("bridge", "CloseRun._lead_stop", r"best, best_ratio = -2, 0\.0",
     "equivalent: any index below 0 is 'none'"),
    ("bridge", "CloseRun._lead_stop", r"if rise < 0\.0:",
     "equivalent: with no rise the lead adds nothing, and a significant pressure already at "
     "its threshold stopped the close in the crossing check before"),
    ("bridge", "significant_pressure_rows", r"if m < 0\.0:",
     "equivalent: with a maximum of exactly 0 the loop averages the readings at or above 0, "
     "which are all 0: the same 0"),
    ("bridge", "Bridge.run", r"delivered = None",
     "equivalent: None is as false as False"),
    ("bridge", "Bridge.run", r"raise ValueError\(None\)",
     "message wording: the refused sample's reason reaches only the log and the failed "
     "close's message"),
    ("bridge", "Bridge.close_until", r'run\.abort\((None|"XXstoppedXX"|"STOPPED"|"stopped", '
     r'None), self\.latest\)|run\.abort\("stopped", None\)',
     "unobservable: the caller went away (cancelled), so nobody reads the result's reason or "
     "last sample; the hand is stopped either way"),
    ("consistency", "residual_components", r'np\.einsum\("NJI,NJK->NIK"',
     "equivalent: einsum's subscripts are arbitrary letters"),
    ("consistency", "_rotations", r"u\[:, :, 2\] /= det",
     "equivalent: det is ±1 there, so dividing by it is multiplying"),
    ("consistency", "_fit_predict", r"SVR\(C=c, gamma=gamma, \)",
     "equivalent: scikit-learn's SVR default epsilon is 0.1, the value passed"),
    ("consistency", "cross_fit", r">= CROSS_FIT_EXACT_MAX|sd >= 1e-12",
     "equivalent but at one value: exactly 2,500 training rows (either solver then), a spread "
     "of exactly 1e-12"),
    ("consistency", "cross_fit", r"zip\(jobs, outs, (strict=(None|False))?\)",
     "equivalent: joblib returns one prediction per job, so zip's strictness never acts"),
    ("consistency", "residual_filter", r"^\+\s+(score|z|scale) = None$",
     "equivalent: overwritten in the first round, and FilterOptions requires one at least "
     "(iterations >= 1)"),
    ("consistency", "choose_gamma", r"decision_function\(z\[va\]\) <= 0\)",
     "equivalent but at one value: a held-out decision of exactly 0"),
    ("consistency", "choose_gamma", r'abs\(r\["heldout_share"\] \+ nu\)',
     "harmless as measured: a ν-SVM's held-out outlier share sat at or above ν for every γ "
     "tried (test_the_gamma_search_counts_held_out_outliers_as_scikit_learn_predicts_them's "
     "data at ν 0.1 to 0.6), so the share closest to ν is also the smallest one"),
    ("consistency", "fit_one_class", r"rng\.choice\(len\(z\), (SEARCH|FIT)_MAX_ROWS, None\)",
     "equivalent: None is as false as False for numpy's choice (no replacement)"),
    ("consistency", "Scaler.transform", r"np\.asarray\(x, (dtype=None)?\) - self\.mean",
     "equivalent: a scaler's mean and scale are float64 (fitted on the filter's and the "
     "policy's float64 copies, or read from the model file), so the subtraction promotes any "
     "input, ints, float32 or lists, to float64 as the copy does"),
    ("consistency", "fit_one_class", r"seed: int = 1\)",
     "harmless: a default seed of 0 or 1; the filter always passes its option's seed"),
    ("consistency", "_cross_fit_approx", r"0\.1, CROSS_FIT_LANDMARKS, 40, \)$",
     "harmless: the landmark draw stays seeded (fit_approx's default, 0), so the filter stays "
     "deterministic; only the option's seed no longer moves the landmarks (the folds it does)"),
    ("consistency", "_cross_fit_approx", r"0\.1, CROSS_FIT_LANDMARKS, 41, seed\)$",
     "harmless: one more iteration of the ADMM solver's 40, towards the same optimum"),
    ("consistency", "cross_fit", r"np\.where\(sd > 1e-12, sd, 2\.0\)",
     "equivalent: a column with sd ≤ 1e-12 standardises to a spread ≤ 1e-12 in either unit, "
     "which _fit_predict fits as a constant: its prediction is the column's mean (± 1e-12)"),
    ("artifact", "write_model", r"^\+\s+old = \"\"$",
     "equivalent: the exception is raised again right after, so nothing reads it"),
    ("bridge", "Bridge._watch_stall", r"if self\._run is not run:",
     "equivalent: close_until's own cleanup frees the hand once the failed close returns"),
    ("bridge", "Bridge.close_until", r"if self\._run is run or run\.phase == DONE:",
     "unreachable from the cell: it differs only if a second close started between the loop "
     "ending this one and its caller resuming, and the supervisor starts a close only after "
     "the previous one returned"),
    ("bridge", "Bridge._watch_stall", r"self\.cfg\.stall_timeout / 3",
     "harmless: the watchdog polls more often, so it trips at its timeout or sooner, never "
     "later"),
    ("bridge", "CloseRun.step", r"if rate >= 0\.0:",
     "equivalent: with no rise the prediction is the reading itself, which the hard check "
     "before it has already compared with the ceiling"),
    ("bridge", "CloseRun.step", r"fast\[k\] = None",
     "equivalent: the flag is only tested for truth"),
    ("bridge", "CloseRun._touching", r"zip\(row, base, (strict=(None|False))?\)",
     "equivalent: a finger's row and its baseline are always nine sensors long"),
    ("bridge", "CloseRun._finish",
     r"np\.asarray\((self\.stop_spt|self\.peak), (dtype=None)?\)",
     "equivalent: lists of Python floats become float64 by default, the dtype given"),
    ("folds", "grouped_subsample", r"replace=None",
     "equivalent: None is as false as False for numpy's choice"),
    ("tactile", "TactileMonitor.__init__", r'float\("-INF"\)',
     "equivalent: float() parses infinity case-insensitively"),
    ("tactile", "TactileMonitor.staleness", r"sleep\(limit / 5\)",
     "the watchdog's poll period: polling more often only trips sooner, still after "
     "stale_after"),
    ("tactile", "TactileMonitor.staleness", r"last >= limit",
     "a sample exactly stale_after old: the spec (no sample for stale_after) holds either way; "
     "the trip moves by at most one poll (stale_after/4)"),
)


# ------------------------------------------------------------------------------ the run


def _files() -> list[str]:
    try:
        out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others",
                              "--exclude-standard"], cwd=ROOT, check=True,
                             capture_output=True).stdout
        return [f for f in out.decode().split("\0") if f and (ROOT / f).is_file()]
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: every file
        skip = {".venv", "runs", "build", ".git", "mutants"}
        return [str(p.relative_to(ROOT)) for p in ROOT.rglob("*")
                if p.is_file() and not skip & set(p.relative_to(ROOT).parts)
                and "__pycache__" not in p.parts]


def scratch(work: Path, mod: Module) -> Path:
    """A copy of the project whose mutmut config names only ``mod``."""
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    for f in _files():
        dst = work / f
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, dst)
    tests = [t for t in mod.tests if (ROOT / t).exists()]
    conf = {
        "source_paths": ["cellctl", "drivers", "policies"],
        "only_mutate": list(mod.files),
        "pytest_add_cli_args_test_selection": tests,
        "pytest_add_cli_args": ["-p", "no:cacheprovider", "-o", "addopts="],
        "use_setproctitle": False,
        "process_isolation": "forkserver" if mod.forkserver else "fork",
        # a mutant whose tests take 5× their clean time hangs: caught (mutmut's default, 15×,
        # let a deadlocked fork hold the run for 6 min)
        "timeout_multiplier": 5.0,
    }
    with (work / "pyproject.toml").open("a") as fh:
        fh.write("\n[tool.mutmut]\n")
        for k, v in conf.items():
            fh.write(f"{k} = {json.dumps(v)}\n")
    conftest = work / "tests" / "conftest.py"
    text = conftest.read_text() if conftest.exists() else ""
    if "def pytest_collection_modifyitems" not in text:
        conftest.write_text(text + _FASTEST_FIRST)
    return work


# mutmut hands a mutant's tests to pytest as a set (in no order) with -x: the first failure
# ends the run, so the fastest tests go first, by the durations mutmut's stats run recorded
# (its state is in the forked worker). A killed mutant then costs its cheapest killing test,
# not on average half of every test that reaches it.
_FASTEST_FIRST = """

import pytest as _pytest  # noqa: E402  (added by bench.mutation to its scratch copy)


@_pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(items):
    try:
        from mutmut.state import state
    except ImportError:
        return
    took = state().duration_by_test
    if took:
        items.sort(key=lambda item: took.get(item.nodeid, 0.0))
"""


def _mutmut(work: Path, *args: str, log: Path | None = None, timeout: float | None = None
            ) -> str:
    # one BLAS/OpenMP thread: a mutant's tests run one at a time on a shared machine, and a
    # fork never inherits a thread pool's held lock
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "NO_COLOR": "1",
           "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "mutmut", *args]
    if log is None:
        return subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True,
                              timeout=timeout).stdout
    with log.open("w") as fh:
        # a session of its own: on timeout the whole group goes (mutmut forks its workers)
        proc = subprocess.Popen(cmd, cwd=work, env=env, stdout=fh, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            return "timeout"
    return ""


def _function(name: str) -> str:
    """``pkg.mod.xǁClassǁmethod__mutmut_3`` → ``Class.method``; ``x_func__mutmut_3`` → func."""
    tail = name.rsplit("__mutmut_", 1)[0].split(".")[-1]
    if tail.startswith("xǁ"):
        return ".".join(p for p in tail[2:].split("ǁ") if p)
    return tail[2:] if tail.startswith("x_") else tail


_MESSAGE = re.compile(r""""[^"]* [^"]*"|'[^']* [^']*'""")


def _changed_strings_only(diff: str) -> bool:
    """The mutant changes only the text of string literals, and each such literal is prose
    (has a space): the wording of a message, not a key, a reason code or a field name."""
    minus = [line[1:] for line in diff.splitlines()
             if line.startswith("-") and not line.startswith("---")]
    plus = [line[1:] for line in diff.splitlines()
            if line.startswith("+") and not line.startswith("+++")]
    if len(minus) != len(plus) or not minus:
        return False
    for a, b in zip(minus, plus, strict=True):
        sa, sb = _MESSAGE.findall(a), _MESSAGE.findall(b)
        strip_a, strip_b = re.sub(r"""(['"]).*?\1""", "S", a), re.sub(r"""(['"]).*?\1""", "S", b)
        if strip_a != strip_b:
            return False
        lits_a = re.findall(r"""(['"])(.*?)\1""", a)
        lits_b = re.findall(r"""(['"])(.*?)\1""", b)
        changed = [(x, y) for x, y in zip(lits_a, lits_b, strict=False) if x != y]
        if not changed or not (sa or sb):
            return False
        if any(" " not in x[1] and " " not in y[1] for x, y in changed):
            return False
        # an f-string's replacement fields are code, not wording
        if any(re.findall(r"\{[^{}]*\}", x[1]) != re.findall(r"\{[^{}]*\}", y[1])
               for x, y in changed):
            return False
    return True


# a logging call, or the lookup of a logger (its name labels the lines it logs)
_LOG_CALL = re.compile(r"(\b_?log\.(debug|info|warning|error|exception)|\.emit"
                       r"|getattr\(self\._log, \w+\)|^\s*self\._log = log\.get)\(")
# the function a call calls, when it is a logging one
_LOG_FUNC = re.compile(r"(\b_?log\.(debug|info|warning|error|exception)|\.emit"
                       r"|getattr\(self\._log, \w+\))$")


def _log_only(diff: str) -> bool:
    """Every changed line lies inside a logging call (``self._log.info(...)``,
    ``self.emit(...)``): the mutant changes what is logged, not what the cell does."""
    lines = [ln for ln in diff.splitlines() if not ln.startswith(("---", "+++", "@@"))]
    minus = [i for i, ln in enumerate(lines) if ln.startswith("-")]
    if not minus:
        return False
    def code(k: int) -> str:  # the line with its string literals blanked
        return re.sub(r"""(['"]).*?\1""", "S", lines[k][1:])

    for i in minus:
        inside = False
        for j in range(i, -1, -1):
            if lines[j].startswith("+"):
                continue
            m = _LOG_CALL.search(code(j))
            if m and j == i:
                inside = True
                break
            if m:
                # the call's own parenthesis is still open when line i starts
                rest = code(j)[m.end():] + "".join(
                    code(k) for k in range(j + 1, i) if not lines[k].startswith("+"))
                depth = 1
                for ch in rest:
                    depth += (ch == "(") - (ch == ")")
                    if depth == 0:
                        break
                inside = depth > 0
                break
            if j < i and not code(j).strip():
                break
        if not inside:
            return False
    return True


def _log_only_in_source(diff: str, files: tuple[str, ...]) -> bool:
    """The mutant changes one line that lies within a statement that is nothing but a logging
    call (beyond the diff's context, which _log_only reads), or the condition of an ``if``
    whose body is nothing but logging calls and that has no ``else``: it changes what or when
    something is logged, not what the cell does. The line is found in the module's source by
    the diff's unchanged lines around it (mutmut shows the function dedented) and read with
    ``ast``."""
    import ast

    lines = [ln for ln in diff.splitlines() if not ln.startswith(("---", "+++", "@@"))]
    minus = [i for i, ln in enumerate(lines) if ln.startswith("-")]
    plus = [i for i, ln in enumerate(lines) if ln.startswith("+")]
    if len(minus) != 1 or len(plus) != 1:
        return False
    header = re.sub(r"#.*$", "", lines[minus[0]][1:]).strip()
    # the original lines (context and the removed one), stripped, and where the removed one is
    orig = [ln[1:].strip() for ln in lines if not ln.startswith("+")]
    at = [i for i, ln in enumerate(lines) if not ln.startswith("+")].index(minus[0])

    def logs(st: ast.stmt, text: str) -> bool:
        return (isinstance(st, ast.Expr) and isinstance(st.value, ast.Call)
                and bool(_LOG_FUNC.search(ast.get_source_segment(text, st.value.func) or "")))

    for rel in files:
        text = (ROOT / rel).read_text(encoding="utf-8")
        src = [ln.strip() for ln in text.splitlines()]
        starts = [k for k in range(len(src) - len(orig) + 1) if src[k:k + len(orig)] == orig]
        if len(starts) != 1:
            continue
        lineno = starts[0] + at + 1
        for node in ast.walk(ast.parse(text)):
            if (isinstance(node, ast.stmt) and logs(node, text)
                    and node.lineno < lineno <= (node.end_lineno or 0)):
                return True  # an argument line of the call (its first line is _log_only's)
            if (isinstance(node, ast.If) and node.lineno == lineno
                    and re.match(r"(el)?if .*:$", header)):
                return not node.orelse and all(logs(st, text) for st in node.body)
    return False


# Survivors whose reason depends on the line replaced as well as on its replacement (the same
# added line is equivalent for one original and a bug for another): (module, function glob,
# regex of the removed lines, regex of the added lines, reason).
EXPLAINED_CHANGES: tuple[tuple[str, str, str, str, str], ...] = (
    ("supervisor", "Supervisor.*", r"self\._(halting|starting) = False$",
     r"self\._(halting|starting) = None$",
     "equivalent: None is as false as False when the flag is cleared (it is only ever tested "
     "for truth)"),
)


def _explain(module: str, function: str, diff: str) -> str:
    import fnmatch
    plus = "\n".join(line for line in diff.splitlines() if line.startswith("+")
                     and not line.startswith("+++"))
    minus = "\n".join(line for line in diff.splitlines() if line.startswith("-")
                      and not line.startswith("---"))
    for mod, fn, rx_minus, rx_plus, why in EXPLAINED_CHANGES:
        if (mod == module and fnmatch.fnmatch(function, fn) and re.search(rx_minus, minus, re.M)
                and re.search(rx_plus, plus, re.M)):
            return why
    for mod, fn, rx, why in EXPLAINED:
        if mod == module and fnmatch.fnmatch(function, fn) and re.search(rx, plus, re.M):
            return why
    return ""


# survivors that change no behaviour of the cell, left out of the counted rate (and listed)
HARMLESS_KINDS = ("message wording", "log only")


@dataclass
class ModuleResult:
    module: str
    counts: dict[str, int] = field(default_factory=dict)
    survivors: list[dict[str, str]] = field(default_factory=list)
    declarations: list[dict[str, str]] = field(default_factory=list)
    seconds: float = 0.0
    partial: bool = False  # the run hit --timeout: mutants not checked are left out

    @classmethod
    def from_dict(cls, m: dict[str, Any]) -> ModuleResult:
        """A stored entry, its survivors classified again with the current rules (EXPLAINED
        may have grown since the run)."""
        r = cls(m["module"], dict(m["mutmut"]), list(m["survivors"]),
                list(m["declaration_mutants"]), float(m["seconds"]), bool(m.get("partial")))
        for sv in r.survivors:
            sv["kind"] = ("log only" if _log_only(sv["diff"])
                          or _log_only_in_source(sv["diff"], MODULES[r.module].files) else
                          "message wording" if _changed_strings_only(sv["diff"])
                          else sv["status"])
            sv["why"] = _explain(r.module, sv["function"], sv["diff"])
        return r

    def summary(self) -> dict[str, object]:
        total = sum(v for k, v in self.counts.items() if k not in ("skipped", "not checked"))
        alive = [s for s in self.survivors]
        wording = [s for s in alive if s["kind"] in HARMLESS_KINDS]
        rest = [s for s in alive if s["kind"] not in HARMLESS_KINDS]
        explained = [s for s in rest if s["why"]]
        d_alive = [d for d in self.declarations if d["outcome"] != "killed"]
        counted = total - len(wording) + len(self.declarations)
        surv = len(rest) + len(d_alive)
        # the textbook mutation score beside our rate: caught / (every mutant less the
        # equivalent ones); only a reason that says plainly "equivalent:" makes a survivor
        # equivalent here (not "equivalent but at one value", "unobservable", "log only", ...)
        equivalent = [s for s in rest if s["why"].startswith("equivalent:")]
        caught = total - len(alive) + len(self.declarations) - len(d_alive)
        scored = total + len(self.declarations) - len(equivalent)
        return {
            "module": self.module, "mutmut": self.counts, "mutants": total,
            "survived": len(alive), "message_wording": len(wording),
            "declarations": len(self.declarations), "declarations_survived": len(d_alive),
            "counted": counted, "counted_survived": surv,
            "survival_rate": round(surv / counted, 4) if counted else 0.0,
            "explained": len(explained), "unexplained": len(rest) - len(explained),
            "equivalent": len(equivalent),
            "mutation_score": round(caught / scored, 4) if scored else 0.0,
            "seconds": round(self.seconds, 1), "partial": self.partial,
        }


def run_mutmut(name: str, mod: Module, out: Path, jobs: int, timeout: float) -> ModuleResult:
    work = scratch(out / "work" / name, mod)
    t0 = time.monotonic()
    partial = _mutmut(work, "run", "--max-children", str(jobs), *mod.names,
                      log=out / f"{name}.mutmut.log", timeout=timeout) == "timeout"
    res = collect(name, mod, work)
    res.partial = res.partial or partial
    res.seconds = time.monotonic() - t0
    return res


def collect(name: str, mod: Module, work: Path) -> ModuleResult:
    """The result of a mutmut run in the scratch copy ``work`` (finished or stopped): its
    statuses and every survivor's diff; partial when some of ``mod``'s mutants are not
    checked."""
    res = ModuleResult(name)
    listing = _mutmut(work, "results", "--all", "true", timeout=600)
    globs = mod.names
    import fnmatch
    for line in listing.splitlines():
        m = re.match(r"\s*(\S+): (.+)$", line)
        if not m:
            continue
        mutant, status = m.group(1), m.group(2).strip()
        if globs and not any(fnmatch.fnmatch(mutant, g) for g in globs):
            continue
        res.counts[status] = res.counts.get(status, 0) + 1
        if status in ("survived", "no tests", "suspicious", "timeout"):
            if status == "timeout":  # a mutant that hangs the tests is caught (by the timeout)
                continue
            diff = _mutmut(work, "show", mutant, timeout=300)
            diff = "\n".join(line for line in diff.splitlines() if not line.startswith("#"))
            fn = _function(mutant)
            kind = ("log only" if _log_only(diff) or _log_only_in_source(diff, mod.files) else
                    "message wording" if _changed_strings_only(diff) else status)
            res.survivors.append({"mutant": mutant, "status": status, "function": fn,
                                  "kind": kind, "why": _explain(name, fn, diff),
                                  "diff": diff.strip()})
    res.partial = res.counts.get("not checked", 0) > 0
    return res


# mutmut's exit codes that mean the tests caught the mutant (a failure, or a hang cut short)
_CAUGHT = {1: "killed", 3: "killed", -24: "timeout", 24: "timeout", 36: "timeout",
           152: "timeout", 255: "timeout"}


def resume_plan(mod: Module, old_works: Path | list[Path], keep: frozenset[str] = frozenset()
                ) -> tuple[list[str], dict[str, int], set[str]]:
    """What to run to finish earlier, cut-short runs of ``mod`` whose scratch copies are
    ``old_works`` (a resume's own copy, then the run it resumed, and so on): the mutants none
    of them caught, the ones that survived (tests were added since) unless named in ``keep``,
    and every mutant of a function whose code changed since (mutmut's own per-function hashes
    decide). Returns (names to run, statuses carried over from the earlier runs, the names in
    ``keep`` that stay survivors unrun: a mutant of the current code whose function did not
    change — an earlier run's name of a changed function may now be another mutant, or none)."""
    import fnmatch

    from mutmut.mutation.file_mutation import mutate_file_contents
    from mutmut.utils.format_utils import get_mutant_name, mangled_name_from_mutant_name

    works = [old_works] if isinstance(old_works, Path) else list(old_works)
    run: list[str] = []
    kept: set[str] = set()
    carried: dict[str, int] = {}
    for f in mod.files:
        olds = []
        for old_work in works:
            meta_path = old_work / "mutants" / (f + ".meta")
            try:
                olds.append(json.loads(meta_path.read_text()))
            except (OSError, ValueError) as err:
                raise SystemExit(f"bench.mutation: --resume: cannot read {meta_path} ({err}); "
                                 "give the scratch copy (<out>/work/<module>) of an earlier "
                                 "run of this module") from err
        here = Path.cwd()
        os.chdir(works[0])  # mutmut reads its config (what not to mutate) from the cwd
        try:
            now = mutate_file_contents(f, (ROOT / f).read_text())
        finally:
            os.chdir(here)
        changed = [{fn for fn, h in now.hash_by_function_name.items()
                    if old["hash_by_function_name"].get(fn) != h} for old in olds]
        for short in now.mutant_names:
            name = get_mutant_name(Path(f), short)
            if mod.names and not any(fnmatch.fnmatch(name, g) for g in mod.names):
                continue
            fn = mangled_name_from_mutant_name(name).rpartition(".")[2]
            caught = [old["exit_code_by_key"].get(name) for old, ch in zip(olds, changed,
                                                                            strict=True)
                      if fn not in ch and old["exit_code_by_key"].get(name) in _CAUGHT]
            if caught:
                code = caught[0]
                carried[_CAUGHT[code]] = carried.get(_CAUGHT[code], 0) + 1
            elif fn not in changed[0] and name in keep:
                kept.add(name)  # a survivor whose harmlessness is in its diff, unchanged
            else:
                run.append(name)
    return run, carried, kept


def run_declarations(name: str, mod: Module, res: ModuleResult, out: Path,
                     timeout: float) -> None:
    decls = [d for d in DECLARATIONS if d.module == name]
    if not decls:
        return
    work = out / "work" / name
    if not work.exists():
        scratch(work, mod)
    tests = [t for t in mod.tests if (ROOT / t).exists()]
    for d in decls:
        old, new = (d.old, d.new) if d.old else _nu_swap_pair()
        path = work / d.file
        original = path.read_text()
        if original.count(old) != 1:
            raise SystemExit(f"bench.mutation: declaration {d.what!r}: {old!r} occurs "
                             f"{original.count(old)} times in {d.file}; update DECLARATIONS")
        path.write_text(original.replace(old, new))
        t0 = time.monotonic()
        try:
            proc = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p",
                                   "no:cacheprovider", *tests], cwd=work,
                                  capture_output=True, text=True, timeout=timeout,
                                  env={**os.environ, "PYTHONPATH": str(work),
                                       "PYTHONDONTWRITEBYTECODE": "1"})
            outcome = "killed" if proc.returncode != 0 else "survived"
            failed = re.findall(r"^FAILED (\S+)", proc.stdout, re.M)
        except subprocess.TimeoutExpired:
            outcome, failed = "killed", ["(timeout)"]
        finally:
            path.write_text(original)
        res.declarations.append({"what": d.what, "file": d.file, "outcome": outcome,
                                 "killed_by": failed[0] if failed else "",
                                 "seconds": f"{time.monotonic() - t0:.1f}"})


def _nu_swap_pair() -> tuple[str, str]:
    """Both ν lines swapped at once: returns the two-line block and its swap."""
    text = (ROOT / "policies/consistency.py").read_text()
    lines = re.findall(r"^    nu_\w+: float = [0-9.]+$", text, re.M)
    if len(lines) != 2:
        raise SystemExit(f"bench.mutation: expected two ν defaults in policies/consistency.py, "
                         f"found {lines}; update DECLARATIONS")
    a, b = lines
    va, vb = a.rsplit("= ", 1)[1], b.rsplit("= ", 1)[1]
    start, end = text.index(a), text.index(b) + len(b)
    block = text[start:end]
    swapped = block.replace(a, a.rsplit("= ", 1)[0] + "= " + vb, 1).replace(
        b, b.rsplit("= ", 1)[0] + "= " + va, 1)
    return block, swapped


def write_report(out: Path, results: list[ModuleResult]) -> None:
    """``mutation.json`` and ``mutation.md``; modules not run this time keep their last entry."""
    path = out / "mutation.json"
    entries: dict[str, dict[str, object]] = {}
    if path.exists():
        try:
            entries = {m["module"]: m for m in json.loads(path.read_text())["modules"]}
        except (ValueError, KeyError, TypeError):
            entries = {}
    for r in results:
        entries[r.module] = {**r.summary(), "survivors": r.survivors,
                             "declaration_mutants": r.declarations}
    mods = [entries[n] for n in MODULES if n in entries]
    path.write_text(json.dumps({"modules": mods}, indent=1, ensure_ascii=False))
    lines = ["# Mutation testing: survivors", "",
             "Command: `python -m bench.mutation` (bench/mutation.py). Rate = surviving / "
             "counted mutants; counted = mutmut's mutants less the survivors that change only "
             "a message's wording or only what is logged, plus the declaration mutants. "
             "Equivalent survivors stay counted (listed with why). Score = the textbook "
             "mutation score, caught (killed or timed out) / (mutants + declarations − the "
             "survivors explained as plainly equivalent).", "",
             "| module | mutmut mutants | killed | survived | wording/log only | declarations "
             "(survived) | rate | unexplained | equivalent | score | s |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for m in mods:
        counts: dict[str, int] = m["mutmut"]  # type: ignore[assignment]
        lines.append(f"| {m['module']} | {m['mutants']} | {counts.get('killed', 0)} | "
                     f"{m['survived']} | {m['message_wording']} | {m['declarations']} "
                     f"({m['declarations_survived']}) | "
                     f"{100 * float(m['survival_rate']):.1f} % "  # type: ignore[arg-type]
                     f"({m['counted_survived']}/{m['counted']}) | {m['unexplained']} | "
                     f"{m.get('equivalent', '')} | "
                     + (f"{100 * float(m['mutation_score']):.1f} % | "  # type: ignore[arg-type]
                        if "mutation_score" in m else " | ")
                     + f"{m['seconds']}{' (timed out: partial)' if m.get('partial') else ''} |")
    for m in mods:
        lines += ["", f"## {m['module']}", ""]
        for d in m["declaration_mutants"]:  # type: ignore[attr-defined]
            lines.append(f"- declaration: {d['what']} — **{d['outcome']}**"
                         + (f" by `{d['killed_by']}`" if d["killed_by"] else ""))
        survivors: list[dict[str, str]] = m["survivors"]  # type: ignore[assignment]
        # the counted ones, grouped by function and reason: each mutant's changed lines only
        groups: dict[tuple[str, str], list[dict[str, str]]] = {}
        for sv in survivors:
            if sv["kind"] not in HARMLESS_KINDS:
                key = (sv["function"], f"{sv['status']}: {sv['why'] or 'UNEXPLAINED'}")
                groups.setdefault(key, []).append(sv)
        for (fn, tag), svs in sorted(groups.items(), key=lambda kv: ("UNEXPLAINED" not in
                                                                     kv[0][1], kv[0])):
            lines += ["", f"### `{fn}` — {tag}", "", "```diff"]
            for sv in svs:
                lines += [ln for ln in sv["diff"].splitlines()
                          if ln[:1] in "+-" and not ln.startswith(("+++", "---"))]
            lines.append("```")
        # the uncounted ones: how many per function (their diffs are in mutation.json)
        harmless: dict[tuple[str, str], int] = {}
        for sv in survivors:
            if sv["kind"] in HARMLESS_KINDS:
                harmless[sv["function"], sv["kind"]] = harmless.get(
                    (sv["function"], sv["kind"]), 0) + 1
        if harmless:
            lines += ["", "Not counted (a message's wording or only what is logged; the diffs "
                      "are in mutation.json): " + ", ".join(
                          f"`{fn}` {n} {kind}" for (fn, kind), n in sorted(harmless.items()))
                      + "."]
    (out / "mutation.md").write_text("\n".join(lines) + "\n")


def _carried_survivors(carry: Path | None, module: str) -> dict[str, dict[str, str]]:
    """--carry: an earlier report's survivors of ``module`` that change only wording or
    logging, or that a reason explains (by the current rules), by mutant name."""
    if carry is None:
        return {}
    for m in json.loads(carry.read_text())["modules"]:
        if m["module"] == module:
            prev = ModuleResult.from_dict(m)
            return {sv["mutant"]: sv for sv in prev.survivors
                    if sv["kind"] in HARMLESS_KINDS or sv["why"]}
    return {}



def defined_functions(files: tuple[str, ...] | list[str]) -> set[str]:
    """Names ``--functions`` accepts for these files: ``f``, ``method`` and ``Class.method``."""
    import ast

    names: set[str] = set()
    for rel in files:
        tree = ast.parse((ROOT / rel).read_text(encoding="utf-8"))
        for node in tree.body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                names.add(node.name)
            elif isinstance(node, ast.ClassDef):
                for m in node.body:
                    if isinstance(m, (ast.FunctionDef, ast.AsyncFunctionDef)):
                        names.update((m.name, f"{node.name}.{m.name}"))  # methods by name too
    return names

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--module", action="append", choices=sorted(MODULES),
                    help="run only this module (repeatable; default: all)")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "mutation")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 2,
                    help="mutmut's parallel workers")
    ap.add_argument("--timeout", type=float, default=3600.0,
                    help="s: the longest one module's mutmut run may take")
    ap.add_argument("--no-declarations", action="store_true")
    ap.add_argument("--only-declarations", action="store_true",
                    help="run only the hand-written declaration mutants (minutes, not hours)")
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--rerun-survivors", type=Path, metavar="JSON",
                    help="run again only the mutants that survived in an earlier run's "
                         "mutation.json (after tests were added: a mutant they killed stays "
                         "killed, as long as no test was weakened)")
    ap.add_argument("--only-unexplained", action="store_true",
                    help="with --rerun-survivors: run again only the survivors no EXPLAINED "
                         "entry accounts for (the explained ones are kept as they were)")
    ap.add_argument("--resume", type=Path, nargs="+", metavar="WORK",
                    help="finish an earlier run of one --module cut short by --timeout: WORK "
                         "is its scratch copy (<out>/work/<module>); runs the mutants it did "
                         "not check or that survived, and all of any function changed since")
    ap.add_argument("--functions", metavar="F,G",
                    help="with one --module: mutate only these functions (methods by name: "
                         "_bounded, or Class.method) instead of its whole list")
    ap.add_argument("--collect", type=Path, metavar="WORK",
                    help="with one --module: write the report of a mutmut run stopped by hand "
                         "from its scratch copy WORK, running nothing (with --resume OLD: the "
                         "run was that resume, OLD's caught mutants are carried)")
    ap.add_argument("--carry", type=Path, metavar="JSON",
                    help="with --resume: an earlier report whose survivors that change only "
                         "wording or logging, or that a reason explains, are carried over "
                         "unrun while their function is unchanged")
    ap.add_argument("--merge", type=Path, nargs="+", metavar="JSON",
                    help="write the report from earlier runs' mutation.json files (survivors "
                         "classified again), running nothing")
    a = ap.parse_args(argv)
    if a.merge:
        a.out.mkdir(parents=True, exist_ok=True)
        merged: dict[str, ModuleResult] = {}
        for f in a.merge:
            for m in json.loads(f.read_text())["modules"]:
                merged[m["module"]] = ModuleResult.from_dict(m)
        (a.out / "mutation.json").unlink(missing_ok=True)
        write_report(a.out, [merged[n] for n in MODULES if n in merged])
        print(f"[mutation] report: {a.out / 'mutation.md'}")
        return 0
    if a.list:
        for n, m in MODULES.items():
            print(f"{n}: {', '.join(m.files)} <- {', '.join(m.tests)}"
                  + (f" [{len(m.names)} function globs]" if m.names else ""))
        return 0
    a.out.mkdir(parents=True, exist_ok=True)
    results = []
    if a.functions:
        if not a.module or len(a.module) != 1:
            raise SystemExit("bench.mutation: --functions needs exactly one --module")
        mod = MODULES[a.module[0]]
        unknown = sorted(set(f.strip() for f in a.functions.split(",") if f.strip())
                         - defined_functions(mod.files))
        if unknown:
            # a glob that matches no mutant would report a clean 0 % over the declarations
            raise SystemExit(f"bench.mutation: {a.module[0]} defines no function "
                             f"{', '.join(unknown)}; see its files: {', '.join(mod.files)}")
        globs = tuple(g for f in a.functions.split(",") if f.strip() for g in (
            f"*.xǁ{f.strip().replace('.', 'ǁ')}__mutmut_*", f"*ǁ{f.strip()}__mutmut_*",
            f"*.x_{f.strip()}__mutmut_*"))
        MODULES[a.module[0]] = Module(mod.files, mod.tests, globs, mod.forkserver)
    if a.collect:
        if not a.module or len(a.module) != 1:
            raise SystemExit("bench.mutation: --collect needs exactly one --module")
        n = a.module[0]
        mod = MODULES[n]
        carried: dict[str, int] = {}
        kept = _carried_survivors(a.carry, n)
        if a.resume:
            todo, carried, unrun = resume_plan(mod, a.resume, frozenset(kept))
            kept = {k: v for k, v in kept.items() if k in unrun}
            mod = Module(mod.files, mod.tests, tuple(todo), mod.forkserver)
        r = collect(n, mod, a.collect)
        for k, v in carried.items():
            r.counts[k] = r.counts.get(k, 0) + v
        for sv in kept.values():
            r.counts[sv["status"]] = r.counts.get(sv["status"], 0) + 1
            r.survivors.append(sv)
        if not a.no_declarations:
            run_declarations(n, MODULES[n], r, a.out, timeout=900)
        results.append(r)
        write_report(a.out, results)
        print(f"[mutation] report: {a.out / 'mutation.md'}")
        return 0
    if a.resume:
        if not a.module or len(a.module) != 1:
            raise SystemExit("bench.mutation: --resume needs exactly one --module")
        n = a.module[0]
        mod = MODULES[n]
        # --carry: an earlier report's survivors that change only wording or logging, or
        # that a reason explains, stay survivors while their function is unchanged
        kept = _carried_survivors(a.carry, n)
        todo, carried, unrun = resume_plan(mod, a.resume, frozenset(kept))
        kept = {k: v for k, v in kept.items() if k in unrun}
        print(f"[mutation] {n}: {sum(carried.values())} caught before and unchanged, "
              f"{len(kept)} harmless or explained survivors carried, {len(todo)} to run",
              flush=True)
        r = run_mutmut(n, Module(mod.files, mod.tests, tuple(todo), mod.forkserver),
                       a.out, a.jobs, a.timeout) if todo else ModuleResult(n)
        for k, v in carried.items():
            r.counts[k] = r.counts.get(k, 0) + v
        for sv in kept.values():
            r.counts[sv["status"]] = r.counts.get(sv["status"], 0) + 1
            r.survivors.append(sv)
        if not a.no_declarations:
            run_declarations(n, mod, r, a.out, timeout=900)
        results.append(r)
        write_report(a.out, results)
        print(f"[mutation] report: {a.out / 'mutation.md'}")
        return 0
    if a.rerun_survivors:
        for m in json.loads(a.rerun_survivors.read_text())["modules"]:
            if a.module and m["module"] not in a.module:
                continue
            prev = ModuleResult.from_dict(m)
            # a survivor that only changes wording or logging is not counted: kept as it was
            kept = [sv for sv in prev.survivors if sv["kind"] in HARMLESS_KINDS
                    or (a.only_unexplained and sv["why"])]
            names = tuple(sv["mutant"] for sv in prev.survivors if sv not in kept)
            print(f"[mutation] {prev.module}: {len(names)} earlier survivors again", flush=True)
            mod = MODULES[prev.module]
            again = (run_mutmut(prev.module, Module(mod.files, mod.tests, names, mod.forkserver),
                                a.out, a.jobs, a.timeout) if names else ModuleResult(prev.module))
            counts = dict(prev.counts)
            for sv in prev.survivors:
                if sv not in kept:
                    counts[sv["status"]] -= 1
            for k, v in again.counts.items():
                counts[k] = counts.get(k, 0) + v
            r = ModuleResult(prev.module, {k: v for k, v in counts.items() if v},
                             again.survivors + kept, prev.declarations,
                             prev.seconds + again.seconds,
                             prev.partial or again.partial)
            results.append(r)
            write_report(a.out, results)
        print(f"[mutation] report: {a.out / 'mutation.md'}")
        return 0
    for n in a.module or list(MODULES):
        mod = MODULES[n]
        if not a.only_declarations:
            print(f"[mutation] {n}: mutmut over {', '.join(mod.files)}", flush=True)
        r = (ModuleResult(n) if a.only_declarations
             else run_mutmut(n, mod, a.out, a.jobs, a.timeout))
        if not a.no_declarations:
            run_declarations(n, mod, r, a.out, timeout=900)
        s = r.summary()
        print(f"[mutation] {n}: {s['counted_survived']}/{s['counted']} survived "
              f"({100 * float(s['survival_rate']):.1f} %), {s['message_wording']} wording/log, "  # type: ignore[arg-type]
              f"{s['unexplained']} unexplained, {s['seconds']} s", flush=True)
        results.append(r)
        write_report(a.out, results)
    print(f"[mutation] report: {a.out / 'mutation.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
