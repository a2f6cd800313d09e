"""The runner around the scenarios: choosing them, ordering them by configuration, rebuilding a
test bed a scenario broke, the table and the CLI's refusals (fake test beds: the runner is
under test here, not the cell)."""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any, ClassVar

import pytest

from cellctl.core.errors import CellError, ConfigError
from cellctl.faults import harness
from cellctl.faults.harness import Result, catalog_markdown, run, select, table
from cellctl.faults.scenario import Case, Scenario


class FakeBed:
    """A test bed whose ``prepare`` fails for the scenarios named in ``breaks``."""

    built: ClassVar[list[FakeBed]] = []
    breaks: ClassVar[set[str]] = set()

    def __init__(self, opts: Any) -> None:
        self.opts = opts
        self.ran: list[str] = []
        self.interposer = None
        self.state = "idle"
        FakeBed.built.append(self)

    async def prepare(self, overrides: dict[str, Any]) -> None:
        if overrides.get("name") in FakeBed.breaks:
            raise CellError("the supervisor did not come back")


def _scenario(name: str, *, fail: bool = False) -> Scenario:
    async def body(c: Case) -> None:
        c.rig.ran.append(name)
        c.check("did it", not fail, name)

    return Scenario(name, "test", "f", "o", body, supervisor=(("name", name),), completes=True)


@pytest.fixture
def fake_beds(monkeypatch: pytest.MonkeyPatch) -> type[FakeBed]:
    FakeBed.built, FakeBed.breaks = [], set()

    @contextlib.asynccontextmanager
    async def bed(opts: Any) -> AsyncIterator[FakeBed]:
        yield FakeBed(opts)

    async def no_verdict(self: Case) -> None:
        pass

    async def at_rest(self: Case, timeout: float = 60.0) -> str:
        return "idle"

    monkeypatch.setattr(harness, "_rig_for", lambda kind: bed)
    monkeypatch.setattr(Case, "verdict", no_verdict)
    monkeypatch.setattr(Case, "rest", at_rest)
    monkeypatch.setattr(Case, "clear_faults", no_verdict)
    return FakeBed


async def test_a_broken_bed_is_rebuilt_for_the_scenarios_after_it(fake_beds: type[FakeBed],
                                                                  tmp_path: Path) -> None:
    fake_beds.breaks = {"b"}
    results = await run([_scenario(n) for n in "abc"], model=tmp_path, workdir=tmp_path)
    by = {r.name: r for r in results}
    assert [r.name for r in results] == ["a", "b", "c"]
    assert by["a"].passed and by["c"].passed
    assert not by["b"].passed and by["b"].error.startswith("the test bed")
    assert [b.ran for b in fake_beds.built] == [["a"], ["c"]]


async def test_the_runner_gives_up_after_a_few_beds(fake_beds: type[FakeBed],
                                                    tmp_path: Path) -> None:
    fake_beds.breaks = set("abcdef")
    results = await run([_scenario(n) for n in "abcdef"], model=tmp_path, workdir=tmp_path)
    assert len(fake_beds.built) == harness.MAX_BEDS and len(results) == 6
    assert not any(r.passed for r in results)
    assert results[-1].error.startswith("not run")


async def test_a_failing_check_fails_the_scenario(fake_beds: type[FakeBed],
                                                  tmp_path: Path) -> None:
    (r,) = await run([_scenario("x", fail=True)], model=tmp_path, workdir=tmp_path)
    assert not r.passed and r.first_failure() == "did it: x"


def test_select_names_what_is_unknown() -> None:
    assert len(select(run_all=True)) >= 30
    assert [s.name for s in select(["disk-full"])] == ["disk-full"]
    with pytest.raises(ConfigError, match="no-such-thing"):
        select(["disk-full", "no-such-thing"])


def test_scenarios_sharing_a_configuration_run_together() -> None:
    def s(name: str, cfg: tuple[Any, ...] = (), last: bool = False) -> Scenario:
        async def body(c: Case) -> None:
            pass
        return Scenario(name, "t", "f", "o", body, supervisor=cfg, last=last)

    order = harness._order([s("a"), s("b", (("x", 1),)), s("c"), s("d", last=True), s("e")])
    assert [x.name for x in order] == ["a", "c", "e", "d", "b"]


def test_table_and_catalogue() -> None:
    rows = [Result("one", "t", True, 1.0), Result("two", "t", False, 2.0, error="boom"),
            Result("three", "t", True, 0.5, skipped="needs a clone")]
    text = table(rows)
    assert "one" in text and "FAIL" in text and "boom" in text and "SKIP" in text
    assert text.splitlines()[-1].startswith("1 of 3 scenarios passed, 1 skipped")
    md = catalog_markdown()
    assert md.startswith("| scenario | layer |") and "`disk-full`" in md


def test_the_cli_refuses_what_it_cannot_run() -> None:
    from cellctl.cli import main

    assert main(["faults", "run"]) == 2  # neither names nor --all
    assert main(["faults", "run", "nope"]) == 2
    assert main(["faults", "run", "--all", "--rate", "0", "--model", "/nonexistent"]) == 2
