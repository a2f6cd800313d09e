"""Bus security with real zenoh sessions built from the shipped production files (issue 11).

The production cell (supervisor + the three `cellctl driver` nodes, each its own identity and
credentials) comes up from systemd/cell.production.toml, systemd/bridge.production.toml and
systemd/zenoh-cell.json5 and cycles; then every row of the identity × action table of
docs/service.md is tried against it with cellctl.security.abuse (each abuse refused, each
rightful action allowed); the recording and the captured logs are scanned for every password.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import re
from pathlib import Path

import pytest

from cellctl.commands import CommandServer, query_command
from cellctl.core import log as cell_log
from cellctl.core.bus import open_session
from cellctl.security import abuse, table
from cellctl.security.acl import CellIdentities, render_cell, render_router
from cellctl.security.table import rows
from tests.cellctl.security_rig import (
    CELL,
    CELL_ACL,
    ROOT,
    ROUTER_ACL,
    Secrets,
    driver_nodes,
    production_files,
)

RATE = 5.0
OTHER = "line3-cell08"  # a second cell of the site (zenoh-site-router.json5)
ID = CellIdentities(CELL)
HMI, PLC, CLI = ID.operator_users

# the rows of docs/service.md's identity × action table (cellctl.security.table: the
# fault-injection harness runs the same rows)
ROWS = rows(CELL, OTHER)


def table_markdown() -> str:
    return table.table_markdown(ROWS)


def test_shipped_acl_files_are_the_generators_output() -> None:
    assert CELL_ACL.read_text() == render_cell(CELL), (
        "systemd/zenoh-cell.json5 is stale: python -m cellctl.security.acl --cell "
        f"{CELL} --out systemd/zenoh-cell.json5")
    cells = re.findall(r"--cell ([A-Za-z0-9_-]+)", ROUTER_ACL.read_text().splitlines()[0])
    assert CELL in cells and ROUTER_ACL.read_text() == render_router(cells)


def test_docs_table_is_the_tested_table() -> None:
    doc = (ROOT / "docs" / "service.md").read_text()
    assert table_markdown() in doc, "docs/service.md's identity × action table is not ROWS"


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from cellctl.core.clock import FakeClock
    from cellctl.teach.direct import direct_demos
    from drivers.sim.teacher import SimTeacher
    from drivers.sim.world import World
    from policies.train import TrainOptions, train

    out = tmp_path_factory.mktemp("model") / "m"
    world = World.from_options({"seed": 3}, FakeClock())
    gen = direct_demos(world, SimTeacher(seed=4, inconsistent_share=0.0), 60)
    train(gen.demos, out, TrainOptions(seed=0))
    return out


@pytest.mark.timeout(240)
async def test_production_cell_cycles_and_refuses_every_abuse(
        tmp_path: Path, model_dir: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    from cellctl.cli import main as cli_main
    from cellctl.run import hold_to_view
    from cellctl.supervisor import build
    from policies.policy import Policy

    logs = io.StringIO()
    cell_log.configure("debug", json=True, stream=logs)
    secrets = Secrets(tmp_path, cells=(CELL, OTHER))
    files = production_files(secrets, model=model_dir, data_dir=tmp_path / "data", rate=RATE)
    assert files.supervisor_bus.access_control()
    policy = Policy.load(model_dir)
    with open_session(files.supervisor_bus) as s:
        async with driver_nodes(files, rate=RATE) as (world, clock):
            sup = build(files.cell, s, policy, clock=clock)
            hold_to_view(sup, clock)
            async with sup:
                server = CommandServer(s, sup)
                assert server.authenticated
                await sup.wait_devices(timeout=20)
                # an operator station starts one cycle as itself
                hmi = secrets.client(HMI, files.endpoint)
                with open_session(hmi) as op:
                    await asyncio.sleep(abuse.SETTLE)
                    r = await asyncio.to_thread(query_command, op, CELL, "start", cycles=1,
                                                sender="alice at line 3", identity=HMI)
                assert r.ok and r.authenticated and r.sender == HMI, r
                assert r.claimed_sender == "alice at line 3"
                assert await sup.wait_resting(60) == "idle", sup.status().get("last_fault")
                # the cellctl CLI, with the operator identity from its unit's credential
                world.new_scene()
                pw = tmp_path / "cli.password"
                pw.write_text(secrets.passwords[CLI] + "\n")
                pw.chmod(0o600)
                monkeypatch.setenv("CELLCTL_BUS_USER", CLI)
                monkeypatch.setenv("CELLCTL_BUS_PASSWORD_FILE", str(pw))
                rc = await asyncio.to_thread(cli_main, ["start", "--cell", CELL, "--connect",
                                                        files.endpoint, "--cycles", "1"])
                assert rc == 0, capsys.readouterr().err
                assert await sup.wait_resting(60) == "idle", sup.status().get("last_fault")
                assert sup.status()["cycle_count"] == 2
                # every row of the table, against the live cell
                results = []
                for row in ROWS:
                    v = await asyncio.to_thread(row.probe, secrets, files.endpoint, s)
                    results.append((row.who, row.what, row.allowed, v))
                assert sup.state == "idle" and sup.status()["cycle_count"] == 2
                server.close()
    wrong = [f"{who}: {what}: expected {'allowed' if exp else 'refused'}, got {v}"
             for who, what, exp, v in results if v.allowed != exp]
    assert not wrong, "\n".join(wrong)
    # the recording: senders as authenticated, claims apart; no password in any byte
    files_written = list((tmp_path / "data").rglob("*.mcap"))
    assert files_written
    from mcap.reader import make_reader

    cmds = []
    for f in files_written:
        assert f.stat().st_mode & 0o007 == 0, f"{f} is readable by others"
        with open(f, "rb") as fh:
            cmds += [json.loads(m.data) for _, _, m in
                     make_reader(fh).iter_messages(topics=["/ctl/command"])]
    starts = [(c["sender"], c["authenticated"], c["claimed_sender"]) for c in cmds
              if c["verb"] == "start" and c["ok"]]
    assert starts[:2] == [(HMI, True, "alice at line 3"),
                          (CLI, True, starts[1][2])] and starts[1][2].endswith("@cellctl-cli")
    blobs = [f.read_bytes() for f in files_written] + [logs.getvalue().encode(),
                                                       capsys.readouterr().out.encode()]
    for user, password in secrets.passwords.items():
        for b in blobs:
            assert password.encode() not in b, f"{user}'s password was written out"
    assert files.supervisor_bus.password
    assert files.supervisor_bus.password not in repr(files.supervisor_bus)
    with contextlib.suppress(Exception):
        cell_log.configure()
