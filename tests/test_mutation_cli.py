"""The mutation runner's --functions refuses a name its module does not define: a glob that
matches no mutant would report a clean 0 % over the declarations alone."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from bench.mutation import MODULES, ROOT, defined_functions


def test_the_functions_the_readme_names_are_defined() -> None:
    names = defined_functions(MODULES["supervisor"].files)
    for f in ("_bounded", "_halt_motion", "_fault", "_record_fault", "_device_changed"):
        assert f in names
    assert "CloseRun.step" in defined_functions(MODULES["bridge"].files)


def test_an_unknown_function_is_refused_by_name(tmp_path: Path) -> None:
    res = subprocess.run([sys.executable, "-m", "bench.mutation", "--module", "bridge",
                          "--functions", "CloseRun.step,no_such_function", "--out",
                          str(tmp_path)],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.returncode != 0
    assert "defines no function no_such_function" in res.stderr
    assert "mutmut over" not in res.stdout  # refused before any run


def _diff(old: str, new: str) -> str:
    return f"--- a\n+++ b\n@@ -1 +1 @@\n-        {old}\n+        {new}\n"


def test_a_reason_can_depend_on_the_line_replaced() -> None:
    """The same added line is equivalent for one original and a bug for another: a flag
    cleared to None instead of False is equivalent; a flag *set* to None instead of True
    stops halting, and must stay unexplained (it was a real survivor: abort's)."""
    from bench.mutation import _explain

    cleared = _explain("supervisor", "Supervisor.abort",
                       _diff("self._halting = False", "self._halting = None"))
    assert cleared.startswith("equivalent")
    assert _explain("supervisor", "Supervisor.abort",
                    _diff("self._halting = True", "self._halting = None")) == ""
    assert _explain("bridge", "Supervisor.abort",
                    _diff("self._halting = False", "self._halting = None")) == ""


def _source_diff(rel: str, line: str, replace: tuple[str, str]) -> str:
    """A one-line mutant of ``rel`` as ``mutmut show`` prints it: the function dedented by a
    method's 4 columns, 3 lines of context each side."""
    src = (ROOT / rel).read_text(encoding="utf-8").splitlines()
    k = [i for i, ln in enumerate(src) if ln.strip() == line]
    assert len(k) == 1, line
    i = k[0]
    before, after = src[i - 3:i], src[i + 1:i + 4]
    new = src[i].replace(*replace)
    assert new != src[i]
    return "\n".join([f"--- {rel}", f"+++ {rel}", "@@ -1,7 +1,7 @@",
                      *(" " + ln[4:] for ln in before), "-" + src[i][4:], "+" + new[4:],
                      *(" " + ln[4:] for ln in after)])


BRIDGE = "drivers/reflex/bridge.py"


@pytest.mark.parametrize(("line", "replace", "log_only"), [
    # the condition of an if whose only statement logs: when it is logged
    ("if failures == 1 or failures % 40 == 0:  # ~once a second, not 40 lines/s",
     ("% 40", "% 41"), True),
    ('if run.result.reason == "behind":', ("==", "!="), True),
    # a line of a logging call beyond the diff's context (the call starts 4 lines above)
    ('"hand.node.max_travel")', ("hand.node", "HAND.NODE"), True),
    # an if whose body acts: a close that fails on a bad read
    ("if run is not None and not run.stopped:", ("and not", "and"), False),
    # the logger's name: it labels what is logged
    ('self._log = log.get("drivers.reflex.bridge")', ('"drivers', 'None, "drivers'), True),
    # a statement that is not a log call
    ("failing_since = now", ("now", "None"), False),
])
def test_a_condition_or_an_argument_of_logging_alone_is_log_only(
        line: str, replace: tuple[str, str], log_only: bool) -> None:
    from bench.mutation import _log_only, _log_only_in_source

    diff = _source_diff(BRIDGE, line, replace)
    assert (_log_only(diff) or _log_only_in_source(diff, (BRIDGE,))) is log_only


def test_a_logging_if_with_an_else_is_not_log_only(tmp_path: Path) -> None:
    """Its condition also decides the else branch, which acts."""
    from bench.mutation import _log_only_in_source

    f = tmp_path / "m.py"
    body = ["class C:", "    def f(self, n):", "        n += 1", "        if n == 1:",
            "            self._log.error(\"failed\", n=n)", "{}", "        return n"]
    diff = "\n".join(["--- m.py", "+++ m.py", "@@ -1,5 +1,5 @@", "     n += 1",
                      "-    if n == 1:", "+    if n != 1:",
                      "         self._log.error(\"failed\", n=n)"])
    f.write_text("\n".join(body).format("        n = 0") + "\n")
    assert _log_only_in_source(diff, (str(f),))  # no else: only when it logs
    f.write_text("\n".join(body).format("        else:\n            n = 0") + "\n")
    assert not _log_only_in_source(diff, (str(f),))


def test_the_textbook_score_leaves_out_only_plainly_equivalent_survivors() -> None:
    """caught / (mutants + declarations − equivalent): 8 killed and 1 timed out of 12 mutmut
    mutants, 2 declarations (1 killed); of the 3 survivors one is plainly equivalent, one only
    logs and one is harmless: (9 + 1) / (12 + 2 − 1)."""
    from bench.mutation import ModuleResult

    def sv(kind: str, why: str) -> dict[str, str]:
        return {"mutant": why, "status": "survived", "function": "f", "kind": kind,
                "why": why, "diff": ""}

    r = ModuleResult("bridge", {"killed": 8, "timeout": 1, "survived": 3},
                     [sv("survived", "equivalent: the same"), sv("log only", ""),
                      sv("survived", "harmless: sooner")],
                     [{"outcome": "killed"}, {"outcome": "survived"}])
    s = r.summary()
    assert (s["equivalent"], s["mutation_score"]) == (1, round(10 / 13, 4))
    assert (s["counted_survived"], s["counted"]) == (3, 13)  # 2 survivors + 1 declaration
