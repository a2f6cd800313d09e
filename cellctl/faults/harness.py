"""Running scenarios: the model they need, the test beds, progress, the verdict table.

``cellctl faults run`` and the tests both call :func:`run`; scenarios that need the same test
bed run on one (one cell brought up once), ordered so that a supervisor restart is needed only
where a scenario's configuration differs from the one before.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from cellctl.core import aio
from cellctl.core.errors import CellError, ConfigError
from cellctl.faults import catalog  # noqa: F401 - registers the scenarios
from cellctl.faults.rig import Rig, RigOptions
from cellctl.faults.scenario import CATALOG, Case, Scenario, ScenarioSkipped
from cellctl.settings import SupervisorSettings

SCENARIO_TIMEOUT = 120.0  # s one scenario may take before it counts as failed
MAX_BEDS = 3  # test beds brought up per kind before the rest is given up


@dataclass
class Result:
    name: str
    layer: str
    passed: bool
    seconds: float
    findings: list[dict[str, Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    error: str = ""
    interposer: dict[str, Any] = field(default_factory=dict)
    skipped: str = ""  # why it could not run here (then it neither passed nor failed)

    def first_failure(self) -> str:
        if self.error:
            return self.error
        for f in self.findings:
            if not f["ok"]:
                return f"{f['check']}: {f['detail']}"
        return ""


def select(names: Iterable[str] = (), run_all: bool = False) -> list[Scenario]:
    names = list(names)
    if run_all or not names:
        return list(CATALOG)
    by_name = {s.name: s for s in CATALOG}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise ConfigError(f"unknown scenario(s) {', '.join(unknown)}; `cellctl faults list` "
                          "shows them", field="scenario")
    return [by_name[n] for n in names]


def ensure_model(data_dir: Path, seed: int = 0, demos: int = 200,
                 echo: Callable[[str], None] = print) -> Path:
    """The policy the harness's cell runs: the embedded default's (the sim teacher's direct
    demonstrations, Algorithm 1), trained at first use and cached under ``data_dir``."""
    from cellctl.run import EmbeddedOptions, default_model_dir, embedded_config, ensure_policy

    opts = EmbeddedOptions(seed=seed, data_dir=data_dir, demos=demos, teacher="direct")
    cfg = embedded_config(opts)
    target = default_model_dir(opts, cfg.cell.cell_id)
    if not target.exists():
        asyncio.run(ensure_policy(opts, cfg, None, None, echo))
    return target


def ceiling_of(s: Scenario) -> float:
    sup = s.overrides().get("supervisor", {})
    return float(sup.get("pressure_ceiling", SupervisorSettings.pressure_ceiling))


def _order(scenarios: list[Scenario]) -> list[Scenario]:
    """Catalogue order, scenarios sharing a supervisor configuration next to each other (the
    default one first)."""
    keys: list[str] = []
    for s in scenarios:
        k = json.dumps(s.overrides(), sort_keys=True)
        if k not in keys:
            keys.append(k)
    keys.sort(key=lambda k: k != "{}")
    return sorted(scenarios, key=lambda s: (keys.index(json.dumps(s.overrides(),
                                                                   sort_keys=True)), s.last))


class BedBroken(CellError):
    """The test bed could not be brought to a scenario's start (it is rebuilt)."""


async def run_one(rig: Rig, s: Scenario) -> Result:
    try:
        await rig.prepare(s.overrides())
    except (CellError, TimeoutError) as err:
        raise BedBroken(f"the test bed could not be readied for {s.name}: "
                        f"{getattr(err, 'message', str(err))}") from err
    case = Case(rig, s, ceiling_of(s))
    t0 = time.monotonic()
    ip0 = _ip_mark(rig)
    error = ""
    try:
        await aio.wait_for(s.body(case), SCENARIO_TIMEOUT)
    except ScenarioSkipped as err:
        return Result(s.name, s.layer, True, time.monotonic() - t0, skipped=err.message)
    except (CellError, TimeoutError, AssertionError) as err:
        error = f"{type(err).__name__}: {getattr(err, 'message', str(err)) or repr(err)}"
    except Exception as err:  # a bug in a scenario: reported, the run goes on
        error = f"{type(err).__name__}: {err}\n{traceback.format_exc(limit=4)}"
    finally:
        with contextlib.suppress(Exception):
            await case.clear_faults()
    t_body = time.monotonic() - t0
    try:
        if not error:
            if s.completes:
                case.check("at rest", await case.rest(60.0) == "idle", rig.state)
            elif not s.recovers:
                await case.recover()
        t_rec = time.monotonic() - t0 - t_body
        await case.verdict()
        case.note(f"time: body {t_body:.1f} s, recovery {t_rec:.1f} s, verdict "
                  f"{time.monotonic() - t0 - t_body - t_rec:.1f} s")
    except (CellError, TimeoutError) as err:
        error = error or f"{type(err).__name__}: {getattr(err, 'message', str(err))}"
    return Result(s.name, s.layer, case.passed and not error, time.monotonic() - t0,
                  [asdict(f) for f in case.findings], case.notes, error, _ip_stats(rig, ip0))


def _ip_mark(rig: Rig) -> dict[str, int]:
    ip = rig.interposer
    return {} if ip is None else {p: len(v) for p, v in ip.latency.items()}


def _ip_stats(rig: Rig, mark: dict[str, int]) -> dict[str, Any]:
    """What the interposer added during one scenario: per plane, p50/p99 ms."""
    ip = rig.interposer
    out: dict[str, Any] = {}
    if ip is None:
        return out
    for plane, lat in ip.latency.items():
        part = sorted(lat[mark.get(plane, 0):])
        if part:
            out[plane] = {"n": len(part), "p50_ms": round(1e3 * part[len(part) // 2], 3),
                          "p99_ms": round(1e3 * part[min(len(part) - 1,
                                                         int(0.99 * len(part)))], 3)}
    return out


async def run(scenarios: list[Scenario], *, model: Path, workdir: Path | None = None,
              rate: float = 5.0, seed: int = 0,
              progress: Callable[[int, int, Scenario, Result | None], None] | None = None
              ) -> list[Result]:
    """Run ``scenarios`` on as few test beds as they allow; one Result each."""
    results: list[Result] = []
    with contextlib.ExitStack() as stack:
        base = workdir or Path(stack.enter_context(tempfile.TemporaryDirectory(
            prefix="cellctl-faults-")))
        total = len(scenarios)
        done = 0
        for kind in ("sim", "production"):
            group = _order([s for s in scenarios if s.rig == kind])
            if not group:
                continue
            runner = _rig_for(kind)
            todo = list(group)
            bed = 0
            while todo:  # a bed a scenario broke is rebuilt for the ones after it
                bed += 1
                if bed > MAX_BEDS:
                    for s in todo:
                        results.append(Result(s.name, s.layer, False, 0.0,
                                              error=f"not run: the test bed broke {MAX_BEDS} "
                                                    "times"))
                    break
                opts = RigOptions(workdir=base / f"{kind}-{bed}", model=model, rate=rate,
                                  seed=seed)
                async with runner(opts) as rig:
                    while todo:
                        s = todo.pop(0)
                        if progress is not None:
                            progress(done, total, s, None)
                        try:
                            res = await run_one(rig, s)
                        except BedBroken as err:
                            res = Result(s.name, s.layer, False, 0.0, error=err.message)
                        results.append(res)
                        done += 1
                        if progress is not None:
                            progress(done, total, s, res)
                        if res.error.startswith("the test bed"):
                            break
    return results


def _rig_for(kind: str) -> Any:
    if kind == "production":
        from cellctl.faults.production import ProductionRig

        return ProductionRig
    return Rig


def table(results: list[Result]) -> str:
    rows = [("scenario", "layer", "result", "s", "why (first failing check)")]
    for r in results:
        mark = "SKIP" if r.skipped else "PASS" if r.passed else "FAIL"
        rows.append((r.name, r.layer, mark, f"{r.seconds:.1f}",
                     (r.skipped or r.first_failure())[:90]))
    w = [max(len(row[i]) for row in rows) for i in range(4)]
    lines = [f"{a:<{w[0]}}  {b:<{w[1]}}  {c:<{w[2]}}  {d:>{w[3]}}  {e}".rstrip()
             for a, b, c, d, e in rows]
    passed = sum(r.passed and not r.skipped for r in results)
    skipped = sum(bool(r.skipped) for r in results)
    lines.append(f"{passed} of {len(results)} scenarios passed"
                 + (f", {skipped} skipped" if skipped else "")
                 + f" in {sum(r.seconds for r in results):.0f} s")
    return "\n".join(lines)


def catalog_markdown(scenarios: list[Scenario] | None = None) -> str:
    """The catalogue as the README lists it (a test keeps the README's copy equal)."""
    rows = ["| scenario | layer | fault | required safe outcome |",
            "| --- | --- | --- | --- |"]
    for s in scenarios if scenarios is not None else CATALOG:
        rows.append(f"| `{s.name}` | {s.layer} | {s.fault} | {s.outcome} |")
    return "\n".join(rows) + "\n"


def to_json(results: list[Result], meta: dict[str, Any]) -> str:
    return json.dumps({"meta": meta, "results": [asdict(r) for r in results]}, indent=2,
                      default=str)


__all__ = ["Result", "catalog_markdown", "ensure_model", "run", "run_one", "select", "table",
           "to_json"]
