"""The mutation runner's --functions refuses a name its module does not define: a glob that
matches no mutant would report a clean 0 % over the declarations alone."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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
