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
