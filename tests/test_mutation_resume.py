"""--resume --carry carries an earlier run's explained survivor only while it is the same mutant:
one of the current code, in a function unchanged since. mutmut numbers a function's mutants in
order, so after a change an old name is another mutant, or none (two such stale names were
counted next to their functions' new mutants in the consistency report)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from bench.mutation import MODULES, ROOT, resume_plan

pytest.importorskip("mutmut")


def test_a_survivor_is_carried_only_while_its_function_is_unchanged(tmp_path: Path) -> None:
    from mutmut.mutation.file_mutation import mutate_file_contents
    from mutmut.utils.format_utils import get_mutant_name, mangled_name_from_mutant_name

    mod = MODULES["tactile"]  # a small file: libcst's mutation of it takes a second, not ten
    f = mod.files[0]
    (tmp_path / "pyproject.toml").write_text(
        f'[tool.mutmut]\nsource_paths = ["cellctl"]\nonly_mutate = ["{f}"]\n')
    here = Path.cwd()
    os.chdir(tmp_path)  # mutmut reads its config from the cwd, as resume_plan runs it
    try:
        now = mutate_file_contents(f, (ROOT / f).read_text())
    finally:
        os.chdir(here)
    names = [get_mutant_name(Path(f), short) for short in now.mutant_names]

    def fn(name: str) -> str:
        return mangled_name_from_mutant_name(name).rpartition(".")[2]

    changed = fn(names[-1])  # the last function: "changed since" the earlier run
    unchanged = next(n for n in names if fn(n) != changed)
    old = next(n for n in names if fn(n) == changed)
    stale = old.rsplit("__mutmut_", 1)[0] + "__mutmut_999"  # a name the current code has not
    hashes = {**now.hash_by_function_name, changed: "changed since"}
    codes = {n: 1 for n in names}  # every current mutant caught before ...
    for n in (unchanged, old, stale):  # ... but these three survived
        codes[n] = 0
    meta = tmp_path / "mutants" / (f + ".meta")
    meta.parent.mkdir(parents=True)
    meta.write_text(json.dumps({"exit_code_by_key": codes, "hash_by_function_name": hashes}))

    run, carried, kept = resume_plan(mod, [tmp_path], frozenset({unchanged, old, stale}))
    assert kept == {unchanged}
    assert stale not in run  # the changed function runs whole, anew
    assert run == [n for n in names if fn(n) == changed]
    assert carried == {"killed": len(names) - len(run) - 1}
