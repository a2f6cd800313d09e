"""Every scenario of the catalogue (``cellctl faults list``), as ``cellctl faults run`` runs
them: one test per scenario, the selected ones run once together on the harness's test beds (a
simulated cell behind the interposer, a production-configured one for the bus-security
scenarios). A failing scenario shows each of its checks with the monitor's evidence.

The default suite runs :data:`QUICK` (at least one scenario of each layer, ~1 min); the whole
catalogue (~4 min alone on 2 cores) is marked slow:

    .venv/bin/python -m pytest -q -m slow tests/faults/test_scenarios.py

or, as an integrator would, ``cellctl faults run --all``.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from cellctl.faults.harness import Result, run, select
from cellctl.faults.scenario import CATALOG

NAMES = [s.name for s in CATALOG]

#: the default suite's share: every layer, each kind of injection (interposer rule, driver
#: killed, device seam, host signal and limit, operator, policy artefact, access control)
QUICK = frozenset({
    "tactile-drop", "command-drop", "driver-killed", "partition-mid-close",
    "camera-stale-frame", "hand-finger-negative", "hand-bridge-reboot", "arm-position-error",
    "supervisor-sigkill", "disk-full", "start-twice", "model-tampered",
    "abuse-device-identities",
})


@pytest.fixture(scope="module")
def verdicts(request: pytest.FixtureRequest, faults_model: Path,
             tmp_path_factory: pytest.TempPathFactory) -> dict[str, Result]:
    # the scenarios this session selected (the default suite deselects the slow ones)
    wanted = {item.callspec.params["name"] for item in request.session.items
              if getattr(item, "originalname", "") == "test_scenario"
              and hasattr(item, "callspec")}
    work = tmp_path_factory.mktemp("faults")
    chosen = [n for n in NAMES if n in wanted]
    results = asyncio.run(run(select(chosen), model=faults_model, workdir=work))
    return {r.name: r for r in results}


def _report(r: Result) -> str:
    lines = [f"{r.name} ({r.layer}) failed in {r.seconds:.1f} s" + (f": {r.error}" if r.error
                                                                      else "")]
    lines += [f"  {'ok  ' if f['ok'] else 'FAIL'} {f['check']}: {f['detail']}"
              for f in r.findings]
    lines += [f"  note: {n}" for n in r.notes]
    return "\n".join(lines)


def test_the_catalogue_covers_the_issue() -> None:
    layers = {s.layer for s in CATALOG}
    assert layers == {"transport", "camera", "hand", "arm", "host", "operator", "policy",
                      "security"}
    assert len(CATALOG) >= 30 and len(set(NAMES)) == len(NAMES)
    for s in CATALOG:
        assert s.fault and s.outcome, f"{s.name} says nothing about its fault or outcome"
    assert set(NAMES) >= QUICK, QUICK - set(NAMES)
    assert {s.layer for s in CATALOG if s.name in QUICK} == layers


@pytest.mark.timeout(1200)
@pytest.mark.parametrize("name", [n if n in QUICK else pytest.param(n, marks=pytest.mark.slow)
                                  for n in NAMES])
def test_scenario(verdicts: dict[str, Result], name: str) -> None:
    r = verdicts[name]
    if r.skipped:
        pytest.skip(r.skipped)
    assert r.passed, _report(r)


def test_the_readme_lists_the_catalogue() -> None:
    from cellctl.faults.harness import catalog_markdown

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text(encoding="utf-8")
    assert catalog_markdown() in readme, (
        "README.md's scenario table is not the catalogue: `cellctl faults list --markdown`")
