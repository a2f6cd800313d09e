"""``cellctl doctor``: passes on a healthy simulated cell (real zenoh, the sim's driver nodes, a
trained model, a recording directory), and names each planted problem with what to do."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from cellctl import doctor
from cellctl.cli import main as cli_main
from cellctl.core.bus import free_port
from cellctl.core.config import from_dict
from drivers.simcell import sim_cell

SYNCED = (0, 0.002)  # adjtimex TIME_OK, 2 ms estimated error


def write_config(path: Path, data: dict[str, Any]) -> Path:
    def val(v: Any) -> str:
        return json.dumps(v)

    lines = []
    for section, fields in data.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {val(v)}" for k, v in fields.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def healthy(tmp: Path, model: Path, ep: str) -> dict[str, Any]:
    return {"cell": {"cell_id": "doc1", "data_dir": str(tmp / "data")},
            "bus": {"mode": "peer", "connect": [ep]},
            "arm": {"backend": "sim"}, "hand": {"backend": "sim"},
            "camera": {"backend": "sim"},
            "policy": {"model": str(model)},
            "recorder": {"directory": "recordings"},
            "doctor": {"shift_hours": 0.5, "timeout": 5.0}}


def problems(rows: list[doctor.Check]) -> list[doctor.Check]:
    return [r for r in rows if r.status == doctor.PROBLEM]


async def run_against_sim(tmp: Path, cfg: dict[str, Any], ep_port: int) -> list[doctor.Check]:
    sim_cfg = from_dict({"cell": {"cell_id": "doc1"}})
    async with sim_cell(sim_cfg, rate=5.0, seed=1,
                        listen=[f"tcp/127.0.0.1:{ep_port}"]):
        return await doctor.run_doctor(write_config(tmp / "cell.toml", cfg))


@pytest.fixture
def synced(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(doctor, "clock_state", lambda: SYNCED)


@pytest.mark.timeout(300)  # a hang guard, not a speed goal: a loaded 2-core host took >120 s
async def test_healthy_sim_cell_passes(tmp_path: Path, trained_model: Path, synced: None
                                       ) -> None:
    port = free_port()
    rows = await run_against_sim(tmp_path, healthy(tmp_path, trained_model,
                                                   f"tcp/127.0.0.1:{port}"), port)
    assert not problems(rows), [(r.area, r.what, r.detail) for r in problems(rows)]
    areas = {(r.area, r.status) for r in rows}
    for area in ("config", "bus", "devices", "model", "recordings", "clock"):
        assert (area, doctor.OK) in areas, area
    dev = {r.what: r.detail for r in rows if r.area == "devices"}
    assert set(dev) == {"arm", "hand", "camera"}
    assert "512×424" in dev["camera"] and "3×9" in dev["hand"]
    model = {r.what: r.detail for r in rows if r.area == "model"}
    assert "trained on 80 demonstrations" in model["demonstrations"]


def tamper(tmp: Path, model: Path) -> dict[str, Any]:
    copy = tmp / "model"
    shutil.copytree(model, copy)
    with open(copy / "report.json", "a") as f:
        f.write(" ")
    return {"policy": {"model": str(copy)}}


Plant = Callable[[Path, Path], dict[str, Any]]
CASES: list[tuple[str, Plant, str, str]] = [
    ("two bad fields", lambda t, m: {"supervisor": {"pressure_ceiling": 400.0,
                                                    "move_speed": -1.0}},
     "supervisor.pressure_ceiling", "supervisor.move_speed"),
    ("unknown section", lambda t, m: {"supervsor": {"x": 1}}, "[supervsor]", "unknown"),
    ("unknown backend", lambda t, m: {"arm": {"backend": "kuka"}}, "arm.backend", "kuka"),
    ("weak password", lambda t, m: {"bus": {"user": "x", "password": "change-me"}},
     "bus.password", "placeholder"),
    ("missing secret", lambda t, m: {"bus": {"user": "x", "password_file": str(t / "nope")}},
     "bus.password_file", "cannot read"),
    ("no model", lambda t, m: {"policy": {"model": ""}}, "[policy] model", "no model"),
    ("tampered model", tamper, "report.json", "checksum"),
    ("wrong checksum", lambda t, m: {"policy": {"model": str(m), "checksum": "ab" * 32}},
     "[policy] checksum", "expects"),
    ("recording dir is a file", lambda t, m: {"recorder": {"directory": str(t / "f" / "r")}},
     "f/r", "not writable"),
    ("no space for a shift", lambda t, m: {"doctor": {"shift_hours": 1e6}}, "free space",
     "needs"),
]


@pytest.mark.timeout(300)  # a hang guard, not a speed goal: a loaded 2-core host took >120 s
@pytest.mark.parametrize("name, plant, what, detail", CASES, ids=[c[0] for c in CASES])
async def test_each_planted_problem_is_named(tmp_path: Path, trained_model: Path, synced: None,
                                             name: str, plant: Plant, what: str,
                                             detail: str) -> None:
    port = free_port()
    (tmp_path / "f").write_text("a file where a directory should be")
    cfg = healthy(tmp_path, trained_model, f"tcp/127.0.0.1:{port}")
    for section, fields in plant(tmp_path, trained_model).items():
        cfg[section] = {**cfg.get(section, {}), **fields}
    if name in ("two bad fields", "unknown section", "unknown backend"):
        rows = await doctor.run_doctor(write_config(tmp_path / "cell.toml", cfg))
    else:
        rows = await run_against_sim(tmp_path, cfg, port)
    bad = problems(rows)
    text = "\n".join(f"{r.what}: {r.detail} → {r.todo}" for r in bad)
    assert bad, f"{name}: nothing flagged"
    assert what in text and detail in text, text
    assert all(r.todo for r in bad), "every problem says what to do"
    if name == "two bad fields":  # both at once, not the first one only
        assert {r.what for r in bad} >= {"supervisor.pressure_ceiling",
                                         "supervisor.move_speed"}


@pytest.mark.timeout(180)  # a hang guard, not a speed goal
async def test_no_cell_on_the_bus(tmp_path: Path, trained_model: Path, synced: None) -> None:
    port = free_port()
    rows = await doctor.run_doctor(write_config(
        tmp_path / "cell.toml", healthy(tmp_path, trained_model, f"tcp/127.0.0.1:{port}")))
    bad = {(r.area, r.what): r for r in problems(rows)}
    assert ("bus", f"tcp/127.0.0.1:{port}") in bad
    assert ("bus", "credentials") in bad


@pytest.mark.timeout(180)  # a hang guard, not a speed goal
async def test_devices_of_another_cell_are_not_ours(tmp_path: Path, trained_model: Path,
                                                    synced: None) -> None:
    port = free_port()
    cfg = healthy(tmp_path, trained_model, f"tcp/127.0.0.1:{port}")
    cfg["cell"]["cell_id"] = "doc2"  # the sim runs doc1
    rows = await run_against_sim(tmp_path, cfg, port)
    missing = {r.what for r in problems(rows) if r.area == "devices"}
    assert missing == {"arm", "hand", "camera"}


def test_unsynchronised_clock_is_a_problem(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(doctor, "clock_state", lambda: (doctor.TIME_ERROR, 16.0))
    rows = doctor.check_clock()
    assert rows[0].status == doctor.PROBLEM and "NTP" in rows[0].todo
    monkeypatch.setattr(doctor, "clock_state", lambda: SYNCED)
    assert doctor.check_clock()[0].status == doctor.OK


def test_clock_state_reads_the_kernel() -> None:
    st = doctor.clock_state()
    assert st is None or (0 <= st[0] <= 5 and st[1] >= 0)


def test_cli_exit_code_and_table(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = write_config(tmp_path / "cell.toml", {"cell": {"cell_id": "bad id"},
                                                "layout": {"pick_area": [1, 0, 0, 1]}})
    assert cli_main(["doctor", "--config", str(cfg)]) == 1
    out = capsys.readouterr().out
    assert "PROBLEM" in out and "cell_id" in out and "layout.pick_area" in out
    assert "fix the config rows first" in out
    assert cli_main(["doctor", "--config", str(cfg), "--json"]) == 1
    rows = json.loads(capsys.readouterr().out)
    config_rows = [r for r in rows if r["area"] == "config"]
    assert {r["status"] for r in config_rows} == {"PROBLEM"} and len(config_rows) == 2
    os.environ.pop("CELLCTL_BUS_USER", None)


@pytest.mark.parametrize("name", ["cell.example.toml", "cell.production.toml",
                                  "bridge.production.toml"])
def test_shipped_configs_have_no_config_problem(name: str) -> None:
    root = Path(__file__).resolve().parents[2] / "systemd"
    rows, cfg = doctor.check_config(root / name)
    assert cfg is not None and not problems(rows), [(r.what, r.detail) for r in rows]
