"""Operator commands over real loopback zenoh sessions: queries, plain puts, events, two cells."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from typing import Any

import pytest

from cellctl.commands import CommandServer, parse_request, put_command, query_command, sender_of
from cellctl.core import aio
from cellctl.core.bus import Inbox, loopback_pair, open_session
from cellctl.core.clock import FakeClock
from cellctl.core.errors import DeviceTimeout, WireError
from cellctl.supervisor import Supervisor
from tests.cellctl.supervisor_fakes import Rig


class Cell:
    def __init__(self, cell_id: str, session: Any) -> None:
        self.rig = Rig(cell_id)
        self.sup = Supervisor(self.rig.config, session, self.rig.policy, clock=FakeClock(),
                              **self.rig.kwargs())
        self.server: CommandServer | None = None

    async def __aenter__(self) -> Cell:
        await self.sup.open()
        self.rig.presence.all()
        self.server = CommandServer(self.sup.session, self.sup)
        await asyncio.sleep(0.01)
        return self

    async def __aexit__(self, *exc: Any) -> None:
        assert self.server is not None
        self.server.close()
        await self.sup.close()


@pytest.fixture
async def bus() -> AsyncIterator[tuple[Any, Any]]:
    a, b = loopback_pair()
    with open_session(a) as cell_side, open_session(b) as operator:
        yield cell_side, operator


async def ask(session: Any, cell: str, verb: str, **kw: Any) -> Any:
    return await asyncio.to_thread(query_command, session, cell, verb, timeout=3.0, **kw)


async def events_until(inbox: Inbox, pred: Any, timeout: float = 3.0) -> list[dict[str, Any]]:
    seen: list[dict[str, Any]] = []

    async def run() -> None:
        while True:
            ev = json.loads((await inbox.get()).payload.to_bytes())
            seen.append(ev)
            if pred(ev):
                return
    await aio.wait_for(run(), timeout)
    return seen


async def test_query_commands_reply_typed_and_publish_events(bus: tuple[Any, Any]) -> None:
    cell_side, op = bus
    async with Cell("a1", cell_side) as cell:
        events = Inbox(op, "cell/a1/ctl/events")
        await asyncio.sleep(0.3)
        st = await ask(op, "a1", "status", sender="alice")
        assert st.ok and st.state == "idle" and st.status["model_checksum"] == "fake-0001"
        assert st.status["devices"] == {"arm": True, "hand": True, "camera": True}
        assert st.sender == "alice"

        bad = await ask(op, "a1", "stop", sender="alice")
        assert not bad.ok and bad.error == "CommandRefused" and "no cycle" in bad.message

        cell.rig.gate.hang["move"] = 1
        ok = await ask(op, "a1", "start", cycles=2, sender="alice")
        assert ok.ok and ok.state_before == "idle" and ok.state == "capture"
        await aio.wait_for(cell.rig.gate.entered.wait(), 3)
        ab = await ask(op, "a1", "abort", sender="bob")
        assert ab.ok and ab.state == "aborted" and cell.rig.arm.stops == 1
        rs = await ask(op, "a1", "reset", sender="bob")
        assert rs.ok and rs.state == "idle"

        seen = await events_until(events, lambda e: e.get("kind") == "command"
                                  and e.get("verb") == "reset")
        cmds = [(e["verb"], e["ok"], e["sender"]) for e in seen if e["kind"] == "command"]
        assert cmds == [("status", True, "alice"), ("stop", False, "alice"),
                        ("start", True, "alice"), ("abort", True, "bob"),
                        ("reset", True, "bob")]
        assert any(e["kind"] == "transition" and e["target"] == "aborted" for e in seen)
        assert all(e["cell_id"] == "a1" for e in seen)
        events.undeclare()


async def test_plain_put_is_obeyed_and_outcome_published(bus: tuple[Any, Any]) -> None:
    cell_side, op = bus
    async with Cell("p1", cell_side) as cell:
        events = Inbox(op, "cell/p1/ctl/events")
        await asyncio.sleep(0.3)
        put_command(op, "p1", "start", cycles=1, sender="plc-7")
        seen = await events_until(events, lambda e: e.get("kind") == "command")
        cmd = next(e for e in seen if e["kind"] == "command")
        assert (cmd["verb"], cmd["ok"], cmd["via"], cmd["sender"]) == ("start", True, "put",
                                                                         "plc-7")
        assert await cell.sup.wait_resting(5) == "idle"
        assert cell.sup.successes == 1
        put_command(op, "p1", "reset", sender="plc-7")  # makes no sense in idle
        seen = await events_until(events, lambda e: e.get("kind") == "command")
        assert seen[-1]["ok"] is False and seen[-1]["error"] == "CommandRefused"
        events.undeclare()


async def test_two_cells_do_not_hear_each_other(bus: tuple[Any, Any]) -> None:
    cell_side, op = bus
    async with Cell("east", cell_side) as east, Cell("west", cell_side) as west:
        west_events = Inbox(op, "cell/west/ctl/events")
        await asyncio.sleep(0.3)
        east.rig.gate.hang["move"] = 0
        r = await ask(op, "east", "start")
        assert r.ok
        put_command(op, "east", "abort")
        await east.sup.wait_state("aborted", timeout=3)
        await asyncio.sleep(0.2)
        assert west.sup.state == "idle" and west.rig.arm.stops == 0
        assert west_events.queue.empty()
        st = await ask(op, "west", "status")
        assert st.status["cell_id"] == "west" and st.status["cycle_count"] == 0
        west_events.undeclare()


async def test_no_supervisor_times_out_clearly(bus: tuple[Any, Any]) -> None:
    _, op = bus
    with pytest.raises(DeviceTimeout, match="no supervisor of cell 'ghost'"):
        await asyncio.to_thread(query_command, op, "ghost", "status", timeout=0.3)


@pytest.mark.parametrize(("payload", "problem"), [
    (b"not json", "not JSON"), (b"[1]", "JSON object"), (b'{"cycles": 0}', "positive"),
    (b'{"cycle": 3}', "unknown command field"), (b"x" * 5000, "too large"),
])
def test_bad_payloads_are_named(payload: bytes, problem: str) -> None:
    with pytest.raises(WireError, match=problem):
        parse_request(payload)


def test_sender_precedence() -> None:
    assert sender_of(b'{"sender": "ops"}', {"sender": "p"}, None) == "ops"
    assert sender_of(b"hmi-2", {}, None) == "hmi-2"
    assert sender_of(None, {"sender": "p"}, None) == "p"
    assert sender_of(None, {}, None) == "unknown"


async def test_bad_payload_refused_over_the_bus(bus: tuple[Any, Any]) -> None:
    cell_side, op = bus
    async with Cell("b1", cell_side) as cell:
        await asyncio.sleep(0.3)

        def raw() -> dict[str, Any]:
            for r in op.get("cell/b1/ctl/start", payload=b"{oops", timeout=3):
                assert r.ok is not None
                return dict(json.loads(r.ok.payload.to_bytes()))
            return {}
        reply = await asyncio.to_thread(raw)
        assert reply["ok"] is False and reply["error"] == "WireError"
        assert cell.sup.state == "idle"


async def test_cli_verbs_against_a_running_cell(bus: tuple[Any, Any],
                                                capsys: pytest.CaptureFixture[str]) -> None:
    from cellctl.cli import main as cli_main

    a, _ = loopback_pair()
    ep = a.listen[0]
    with open_session(a) as cell_side:
        async with Cell("cli1", cell_side) as cell:
            def cli(*args: str) -> int:
                return cli_main([*args, "--cell", "cli1", "--connect", ep, "--sender", "op"])

            assert await asyncio.to_thread(cli, "status") == 0
            out = capsys.readouterr().out
            assert "cell cli1: idle" in out and "arm=up" in out and "fake-0001" in out
            assert await asyncio.to_thread(cli, "stop") == 2
            assert "stop refused by cell cli1" in capsys.readouterr().err
            assert await asyncio.to_thread(cli, "start", "--cycles", "1") == 0
            assert "start: ok (idle → capture)" in capsys.readouterr().out
            assert await cell.sup.wait_resting(5) == "idle"
            assert await asyncio.to_thread(cli, "status", "--json") == 0
            # the supervisor in this process logs to stdout too: take the reply line
            line = next(ln for ln in capsys.readouterr().out.splitlines()
                        if ln.startswith('{"ok"'))
            st = json.loads(line)
            assert st["status"]["successes"] == 1 and st["sender"] == "op"


async def test_serve_runs_until_stopped_and_answers_commands() -> None:
    from cellctl.supervisor import serve

    a, b = loopback_pair()
    rig = Rig("srv1")
    rig.config.bus = a
    rig.settings.recorder.enabled = False
    stop = asyncio.Event()
    task = asyncio.create_task(serve(rig.config, rig.policy, stop=stop, clock=FakeClock(),
                                     **rig.kwargs()))
    rig.presence.all()
    await asyncio.sleep(0.3)  # serve opens the listening session first
    assert not task.done(), task.exception()
    with open_session(b) as op:
        await asyncio.sleep(0.3)
        r = await ask(op, "srv1", "start", cycles=1)
        assert r.ok
        for _ in range(50):
            st = await ask(op, "srv1", "status")
            if st.state == "idle":
                break
            await asyncio.sleep(0.05)
        assert st.status["successes"] == 1
    stop.set()
    final = await aio.wait_for(task, 10)
    assert final["state"] == "idle" and final["cycle_count"] == 1


async def test_abort_does_not_wait_behind_a_start_resetting_the_arm(bus: tuple[Any, Any]
                                                                     ) -> None:
    cell_side, op = bus
    async with Cell("r1", cell_side) as cell:
        await asyncio.sleep(0.3)
        await cell.sup.abort()
        cell.rig.gate.hang["reset"] = 0  # the arm takes its time to reset
        starting = asyncio.create_task(ask(op, "r1", "start"))
        await aio.wait_for(cell.rig.gate.entered.wait(), 3)
        t0 = asyncio.get_running_loop().time()
        await asyncio.to_thread(put_command, op, "r1", "abort")  # the reset is still pending
        await asyncio.sleep(0.3)
        ab = await ask(op, "r1", "status")
        assert asyncio.get_running_loop().time() - t0 < 2.0 and ab.state == "aborted"
        cell.rig.gate.release.set()
        started = await starting
        # the abort came in between: that start must not set the cell moving
        assert cell.sup.state == "aborted"
        assert not started.ok or started.state == "aborted"
