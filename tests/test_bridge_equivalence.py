"""bench.bridge_equivalence finds a change of behaviour in the bridge's close, and none where
there is none."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.bridge_equivalence import BRIDGE, ROOT, load_source, one_close


def _closes(src: str, tmp: Path, n: int) -> list[str]:
    base = load_source(src, tmp)
    return [one_close(seed, base) for seed in range(n)]


def test_the_working_trees_bridge_is_identical_to_itself(tmp_path: Path) -> None:
    got = _closes((ROOT / BRIDGE).read_text(), tmp_path, 300)
    assert {"ceiling", "threshold"} <= {g.split("+")[0] for g in got}  # the closes stop


@pytest.mark.parametrize(("line", "changed"), [
    ("if mx[k] >= ceiling and mx[k] > hard_v:", "if mx[k] > ceiling and mx[k] > hard_v:"),
    ("margin = self.cfg.free_margin if free or yielding else self.cfg.rise_margin",
     "margin = self.cfg.rise_margin"),
    ("self.peak = list(self.spt)", "self.peak = [0.0, 0.0, 0.0]"),
])
def test_a_change_of_behaviour_is_found(tmp_path: Path, line: str, changed: str) -> None:
    src = (ROOT / BRIDGE).read_text()
    assert src.count(line) == 1
    with pytest.raises(AssertionError):
        _closes(src.replace(line, changed), tmp_path, 2000)
