"""Mutation testing of the safety- and correctness-critical modules (issue 15).

    python -m bench.mutation                      # every module below, report under runs/mutation
    python -m bench.mutation --module bridge      # one module (repeatable)
    python -m bench.mutation --list               # the modules, their files and tests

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
                      "tests/drivers/test_bridge_prediction.py")),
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
        ("tests/cellctl/test_supervisor.py", "tests/cellctl/test_supervisor_safety.py"),
        names=tuple(f"cellctl.supervisor.runner.xǁSupervisorǁ{f}__mutmut_*" for f in (
            "start", "stop", "abort", "reset", "_fault", "_record_fault", "_device_changed",
            "_halt_motion", "_second_line_stop", "_bounded"))),
    # the consistency filter (eq. 3 and the residual filter) and its options' validation
    "consistency": Module(("policies/consistency.py",),
                          ("tests/policies/test_consistency.py",
                           "tests/policies/test_consistency_defaults.py")),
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
    ("bridge", "CloseRun.__init__", r"(period: float = 1\.025|command_lag: float = 1\.0"
     r"|deceleration: float = )",
     "unused defaults: the bridge always passes the hand's period, lag and deceleration"),
    ("bridge", "CloseRun.__init__", r"0\.0 if \(not math\.isfinite\(deceleration\)\) and False",
     "equivalent: 0.5 / inf is 0.0, the value the guard gives"),
    ("bridge", "CloseRun.step", r"if rate >= 0\.0:",
     "equivalent: with no rise the prediction is the reading itself, which the hard check "
     "before it has already compared with the ceiling"),
    ("bridge", "CloseRun.step", r"if rate > 1\.0:",
     "harmless for integer sensor counts: a rise under 1 count/s adds under 0.1 count over "
     "any look-ahead the config allows, never lifting a reading ≤ ceiling − 1 to the ceiling"),
    ("bridge", "CloseRun.step", r"if vel\[k\] >= v:",
     "equivalent: at equal speeds either one is taken"),
    ("bridge", "CloseRun.step", r"if age >= self\.max_lag:",
     "equivalent: the running maximum is the same whether ties replace it"),
    ("bridge", "CloseRun.step", r"fast\[k\] = None",
     "equivalent: the flag is only tested for truth"),
    ("bridge", "CloseRun.step", r"steps if steps > 1 else 1",
     "equivalent: a one-step gap is one period either way"),
    ("bridge", "CloseRun.step", r"\[v if v <= cap else cap",
     "equivalent: at v == cap both branches give the same value"),
    ("bridge", "CloseRun._touching", r"zip\(row, base, (strict=(None|False))?\)",
     "equivalent: a finger's row and its baseline are always nine sensors long"),
    ("bridge", "CloseRun._finish",
     r"(np\.(asarray|array)\((s\.pressure|self\.stop_spt|s\.flex|self\.peak), "
     r"(dtype=None)?\)|over\.astype\(None\))",
     "equivalent for the samples the backends make (float32, as TactileSample declares); "
     "lists of Python floats become float64 by default"),
    ("bridge", "CloseRun.abort", r"self\.reason, self\.finger, self\.phase = reason, [-+][12],",
     "unobservable: a close stopped before any sample ends in an error, never a CloseResult, "
     "so its finger is reported nowhere"),
    ("folds", "grouped_folds", r"np\.zeros\(\(len\(groups\), 2\)\)",
     "equivalent: GroupKFold reads only the number of rows of X, never its columns"),
    ("folds", "grouped_subsample", r"if len\(uniq\) < max_groups",
     "equivalent: with exactly max_groups demonstrations, drawing all of them without "
     "replacement keeps every row in its order, as the shortcut does"),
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
    }
    with (work / "pyproject.toml").open("a") as fh:
        fh.write("\n[tool.mutmut]\n")
        for k, v in conf.items():
            fh.write(f"{k} = {json.dumps(v)}\n")
    return work


def _mutmut(work: Path, *args: str, log: Path | None = None, timeout: float | None = None
            ) -> str:
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "NO_COLOR": "1"}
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


_LOG_CALL = re.compile(r"(\b_?log\.(debug|info|warning|error|exception)|\.emit"
                       r"|getattr\(self\._log, \w+\))\(")


def _log_only(diff: str) -> bool:
    """Every changed line lies inside a logging call (``self._log.info(...)``,
    ``self.emit(...)``): the mutant changes what is logged, not what the cell does."""
    lines = [ln for ln in diff.splitlines() if not ln.startswith(("---", "+++", "@@"))]
    minus = [i for i, ln in enumerate(lines) if ln.startswith("-")]
    if not minus:
        return False
    for i in minus:
        inside = False
        for j in range(i, -1, -1):
            if lines[j].startswith("+"):
                continue
            text = re.sub(r"""(['"]).*?\1""", "S", lines[j][1:])
            opened = sum(
                re.sub(r"""(['"]).*?\1""", "S", lines[k][1:]).count("(")
                - re.sub(r"""(['"]).*?\1""", "S", lines[k][1:]).count(")")
                for k in range(j, i + 1) if not lines[k].startswith("+"))
            if _LOG_CALL.search(text) and (opened > 0 or j == i):
                inside = True
                break
            if j < i and not text.strip():
                break
        if not inside:
            return False
    return True


def _explain(module: str, function: str, diff: str) -> str:
    import fnmatch
    plus = "\n".join(line for line in diff.splitlines() if line.startswith("+")
                     and not line.startswith("+++"))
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
            sv["kind"] = ("log only" if _log_only(sv["diff"]) else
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
        return {
            "module": self.module, "mutmut": self.counts, "mutants": total,
            "survived": len(alive), "message_wording": len(wording),
            "declarations": len(self.declarations), "declarations_survived": len(d_alive),
            "counted": counted, "counted_survived": surv,
            "survival_rate": round(surv / counted, 4) if counted else 0.0,
            "explained": len(explained), "unexplained": len(rest) - len(explained),
            "seconds": round(self.seconds, 1), "partial": self.partial,
        }


def run_mutmut(name: str, mod: Module, out: Path, jobs: int, timeout: float) -> ModuleResult:
    work = scratch(out / "work" / name, mod)
    res = ModuleResult(name)
    t0 = time.monotonic()
    res.partial = _mutmut(work, "run", "--max-children", str(jobs), *mod.names,
                          log=out / f"{name}.mutmut.log", timeout=timeout) == "timeout"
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
            kind = ("log only" if _log_only(diff) else
                    "message wording" if _changed_strings_only(diff) else status)
            res.survivors.append({"mutant": mutant, "status": status, "function": fn,
                                  "kind": kind, "why": _explain(name, fn, diff),
                                  "diff": diff.strip()})
    res.seconds = time.monotonic() - t0
    return res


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
             "Equivalent survivors stay counted (listed with why).", "",
             "| module | mutmut mutants | killed | survived | wording/log only | declarations "
             "(survived) | rate | unexplained | s |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for m in mods:
        counts: dict[str, int] = m["mutmut"]  # type: ignore[assignment]
        lines.append(f"| {m['module']} | {m['mutants']} | {counts.get('killed', 0)} | "
                     f"{m['survived']} | {m['message_wording']} | {m['declarations']} "
                     f"({m['declarations_survived']}) | "
                     f"{100 * float(m['survival_rate']):.1f} % "  # type: ignore[arg-type]
                     f"({m['counted_survived']}/{m['counted']}) | {m['unexplained']} | "
                     f"{m['seconds']}{' (timed out: partial)' if m.get('partial') else ''} |")
    for m in mods:
        lines += ["", f"## {m['module']}", ""]
        for d in m["declaration_mutants"]:  # type: ignore[attr-defined]
            lines.append(f"- declaration: {d['what']} — **{d['outcome']}**"
                         + (f" by `{d['killed_by']}`" if d["killed_by"] else ""))
        for sv in m["survivors"]:  # type: ignore[attr-defined]
            tag = sv["kind"] if sv["kind"] in HARMLESS_KINDS else (
                f"{sv['status']}: {sv['why'] or 'UNEXPLAINED'}")
            lines += ["", f"### `{sv['function']}` — {tag}", "", "```diff", sv["diff"], "```"]
    (out / "mutation.md").write_text("\n".join(lines) + "\n")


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
    if a.rerun_survivors:
        for m in json.loads(a.rerun_survivors.read_text())["modules"]:
            if a.module and m["module"] not in a.module:
                continue
            prev = ModuleResult.from_dict(m)
            names = tuple(sv["mutant"] for sv in prev.survivors)
            print(f"[mutation] {prev.module}: {len(names)} earlier survivors again", flush=True)
            mod = MODULES[prev.module]
            again = (run_mutmut(prev.module, Module(mod.files, mod.tests, names, mod.forkserver),
                                a.out, a.jobs, a.timeout) if names else ModuleResult(prev.module))
            counts = dict(prev.counts)
            for sv in prev.survivors:
                counts[sv["status"]] -= 1
            for k, v in again.counts.items():
                counts[k] = counts.get(k, 0) + v
            r = ModuleResult(prev.module, {k: v for k, v in counts.items() if v},
                             again.survivors, prev.declarations, prev.seconds + again.seconds,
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
