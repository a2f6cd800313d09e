"""Operator command validation without the bus: payloads, claimed senders, command keys and
the server's answer for each (the transport itself is tested over real zenoh in
test_commands.py and test_security.py)."""

from __future__ import annotations

import asyncio
import json
from types import SimpleNamespace
from typing import Any

import pytest

from cellctl.commands import CommandReply, CommandServer, identity_of, parse_request, sender_of
from cellctl.core import aio
from cellctl.core.errors import CommandRefused, WireError
from cellctl.core.keys import Keys


@pytest.mark.parametrize(("payload", "expected"), [
    (None, {}), (b"", {}), (b"{}", {}), (b'{"cycles": 1}', {"cycles": 1}),
    (b'{"cycles": null}', {"cycles": None}), (b'{"sender": "hmi"}', {"sender": "hmi"}),
    (b"x" * 4096 if False else b'{"cycles": 2, "sender": "' + b"a" * 4000 + b'"}', None),
    # exactly the 4,096-byte limit: still a command (the limit is what may be sent)
    (b'{"sender": "' + b"a" * 4082 + b'"}', {"sender": "a" * 4082}),
])
def test_good_payloads_are_read(payload: bytes | None, expected: dict[str, Any] | None) -> None:
    got = parse_request(payload)
    if expected is None:  # 4,029 bytes: within the 4,096-byte limit
        assert got["cycles"] == 2 and len(got["sender"]) == 4000
    else:
        assert got == expected


@pytest.mark.parametrize(("payload", "problem"), [
    (b'{"cycles": true}', "positive integer, got True"),
    (b'{"cycles": 1.5}', "positive integer, got 1.5"),
    (b'{"cycles": "3"}', "positive integer, got '3'"),
    (b'{"cycles": -1}', "positive integer, got -1"),
    (b'{"cycles": 0}', "positive integer, got 0"),
    (b'"start"', "must be a JSON object"),
    (b'{"cycles": 1, "x": 1, "a": 2}', "unknown command field(s) ['a', 'x']; known: cycles"),
    (b"{" + b" " * 4095 + b"}", "4097 bytes is too large"),
    (b"{oops", "not JSON"),
    (b"[1,", 'send {"cycles": N} or nothing'),  # what to do instead
])
def test_bad_payloads_name_the_problem(payload: bytes, problem: str) -> None:
    with pytest.raises(WireError) as err:
        parse_request(payload)
    assert problem in err.value.message


class Attachment:
    def __init__(self, raw: bytes) -> None:
        self.raw = raw

    def to_bytes(self) -> bytes:
        return self.raw


class Broken:
    def to_bytes(self) -> bytes:
        raise RuntimeError("the attachment went away")


ZID = SimpleNamespace(source_id=SimpleNamespace(zid="abc123"))


@pytest.mark.parametrize(("attachment", "request_", "source", "expected"), [
    (Attachment(b'{"sender": "ops"}'), {"sender": "p"}, ZID, "ops"),
    (b'{"sender": "ops"}', {}, None, "ops"),
    (Attachment(b"  hmi-2 \n"), {}, None, "hmi-2"),
    (Attachment(b'{"other": 1}'), {"sender": "p"}, None, "p"),  # no sender in it: next source
    (Attachment(b'{"sender": ""}'), {}, ZID, "zid:abc123"),
    (Attachment(b"{not json"), {}, None, "unknown"),
    (Attachment(b"   "), {"sender": "p"}, None, "p"),
    (None, {"sender": "p"}, ZID, "p"),
    (None, {"sender": ""}, ZID, "zid:abc123"),
    (None, {}, SimpleNamespace(source_id=None), "unknown"),
    (None, {}, SimpleNamespace(), "unknown"),
    (None, {}, None, "unknown"),
    (Attachment(b"h" * 300), {}, None, "h" * 128),
    (Attachment(json.dumps({"sender": "s" * 300}).encode()), {}, None, "s" * 128),
    (None, {"sender": "r" * 300}, None, "r" * 128),
    (None, {"sender": 42}, None, "42"),
    # undecodable bytes are replaced, not a reason to drop the claim
    (Attachment(b"\xffops"), {"sender": "p"}, None, "\ufffdops"),
    (Broken(), {"sender": "p"}, None, "p"),  # an attachment that cannot be read at all
])
def test_the_claimed_sender_and_its_precedence(attachment: Any, request_: dict[str, Any],
                                               source: Any, expected: str) -> None:
    assert sender_of(attachment, request_, source) == expected


KEYS = Keys("c1")


@pytest.mark.parametrize(("key", "expected"), [
    ("cell/c1/ctl/start", None),
    ("cell/c1/ctl/start/alice", "alice"),
    ("cell/c1/ctl/start/*", CommandRefused),
    ("cell/c1/ctl/start/$*", CommandRefused),
    ("cell/c1/ctl/start/a?b", CommandRefused),
    ("cell/c1/ctl/start/a#b", CommandRefused),
    ("cell/c1/ctl/start/alice/bob", CommandRefused),
    ("cell/c1/ctl/start/", CommandRefused),
    ("cell/c1/ctl/startx", CommandRefused),
    ("cell/c2/ctl/start/alice", CommandRefused),
    ("cell/c1/ctl/**", CommandRefused),
])
def test_command_keys(key: str, expected: Any) -> None:
    if expected is CommandRefused:
        with pytest.raises(CommandRefused) as err:
            identity_of(key, KEYS, "start")
        assert "cell/c1/ctl/start/<your zenoh user name>" in err.value.message
        assert err.value.context.get("verb") == "start"
    else:
        assert identity_of(key, KEYS, "start") == expected


def test_a_reply_round_trips_and_a_bad_one_is_named() -> None:
    r = CommandReply(True, "start", "capture", "idle", "start accepted", sender="alice",
                     authenticated=True, status={"state": "idle"})
    back = CommandReply.from_json(r.to_json())
    assert back == r
    extra = json.loads(r.to_json())
    extra["from_the_future"] = 1  # a newer cell's reply: unknown fields are ignored
    assert CommandReply.from_json(json.dumps(extra).encode()) == r
    for bad in (b"{oops", b"[1, 2]", b'{"verb": "start"}'):
        with pytest.raises(WireError, match="malformed command reply"):
            CommandReply.from_json(bad)


# ------------------------------------------------------------ the server's answer, no bus

class Stub:
    """Absorbs the server's declarations (the bus is not under test here)."""

    def __init__(self) -> None:
        self.put: list[bytes] = []

    def declare_queryable(self, *a: Any, **k: Any) -> Stub:
        return self

    def declare_subscriber(self, *a: Any, **k: Any) -> Stub:
        return self

    def declare_publisher(self, *a: Any, **k: Any) -> Stub:
        return self

    def undeclare(self) -> None:
        pass


class Sup:
    def __init__(self) -> None:
        self.keys = KEYS
        self.state = "idle"
        self.event_hooks: list[Any] = []
        self.calls: list[tuple[str, Any, str]] = []
        self.cycle = None
        self.recorder = None

    def status(self) -> dict[str, Any]:
        return {"state": self.state}

    async def start(self, cycles: int | None = None, sender: str = "") -> str:
        self.calls.append(("start", cycles, sender))
        self.state = "capture"
        return self.state

    async def abort(self, sender: str = "") -> str:
        self.calls.append(("abort", None, sender))
        self.state = "aborted"
        return self.state

    async def stop(self, sender: str = "") -> str:
        raise CommandRefused("stop refused in state idle: no cycle is running", verb="stop",
                             state="idle")

    async def reset(self, sender: str = "") -> str:
        raise ZeroDivisionError("a bug")


class Recorder:
    def __init__(self) -> None:
        self.commands: list[tuple[Any, ...]] = []

    def command(self, *args: Any, **kw: Any) -> None:
        self.commands.append((*args, kw))


def server(authenticated: bool) -> tuple[CommandServer, Sup, list[dict[str, Any]]]:
    sup = Sup()
    sup.recorder = Recorder()  # type: ignore[assignment]
    srv = CommandServer(Stub(), sup, authenticated=authenticated)  # type: ignore[arg-type]
    events: list[dict[str, Any]] = []
    srv._publish_event = events.append  # type: ignore[method-assign]
    return srv, sup, events


# (authenticated bus, key, payload, attachment) → (ok, error, sender, claimed, authenticated)
HANDLE = [
    pytest.param(False, None, b'{"cycles": 2}', b"hmi", (True, "", "hmi", "hmi", False),
                 id="open-bus-claim"),
    pytest.param(False, "cell/c1/ctl/start/alice", None, None,
                 (True, "", "alice", "alice", False), id="open-bus-key-names-it"),
    pytest.param(False, "cell/c1/ctl/start/alice", None, b"hmi",
                 (True, "", "hmi", "hmi", False), id="open-bus-claim-over-key"),
    pytest.param(True, "cell/c1/ctl/start/alice", None, b"mallory",
                 (True, "", "alice", "mallory", True), id="acl-identity-over-claim"),
    pytest.param(True, "cell/c1/ctl/start", None, b"alice",
                 (False, "CommandRefused", "alice", "alice", False), id="acl-bare-key-refused"),
    pytest.param(True, "cell/c1/ctl/start/*", None, None,
                 (False, "CommandRefused", "unknown", "", False), id="wildcard"),
    pytest.param(False, None, b"{oops", None, (False, "WireError", "unknown", "", False),
                 id="bad-payload"),
]


@pytest.mark.parametrize(("acl", "key", "payload", "attachment", "expected"), HANDLE)
async def test_the_server_answers_every_command(acl: bool, key: str | None, payload: Any,
                                                attachment: Any, expected: tuple[Any, ...]
                                                ) -> None:
    srv, sup, events = server(acl)
    reply = await srv.handle("start", payload, attachment=attachment, key=key)
    ok, sender = expected[0], expected[2]
    assert (reply.ok, reply.error, reply.sender, reply.claimed_sender,
            reply.authenticated) == expected
    assert reply.state_before == "idle"
    if ok:
        assert sup.calls == [("start", 2 if payload else None, sender)]
        assert (reply.state, reply.message) == ("capture", "start accepted")
    else:
        assert sup.calls == [] and reply.state == "idle"
    (event,) = events
    assert event["kind"] == "command" and event["ok"] == ok and event["sender"] == sender
    assert "status" not in event
    assert (event["claimed_sender"], event["authenticated"]) == (expected[3], expected[4])
    # the MCAP log gets the same outcome, with its sender and claim apart
    assert sup.recorder.commands == [(  # type: ignore[attr-defined]
        "start", sender, "query", ok, reply.message, "idle", reply.state,
        {"claimed_sender": expected[3], "authenticated": expected[4]})]


async def test_refusals_bugs_and_status_answer_without_raising() -> None:
    srv, sup, events = server(False)
    sup.state = "fault"  # the reply's state is the cell's own, whatever state it is in
    r = await srv.handle("stop", None, attachment=b"hmi", via="put")
    assert (r.ok, r.error, r.state, r.state_before) == (False, "CommandRefused", "fault",
                                                        "fault")
    assert r.message == "stop refused in state idle: no cycle is running"
    # a refusal still says who asked and how: the operator's screen and the log need it
    assert (r.sender, r.via) == ("hmi", "put")
    r = await srv.handle("reset", None, attachment=b"ops", via="put")
    assert (r.ok, r.error) == (False, "CellError")
    assert r.message == "internal error: ZeroDivisionError: a bug"
    assert (r.sender, r.via, r.state, r.state_before) == ("ops", "put", "fault", "fault")
    sup.state = "idle"
    r = await srv.handle("status", None)
    assert (r.ok, r.message, r.status) == (True, "status", {"state": "idle"})
    assert (r.state, r.state_before, r.via) == ("idle", "idle", "query")
    assert events[-1]["status"] == {"state": "idle"}
    r = await srv.handle("abort", None, attachment=b"ops")
    assert (r.ok, r.state, r.state_before, sup.calls[-1]) == (True, "aborted", "idle",
                                                               ("abort", None, "ops"))
    assert [e["verb"] for e in events] == ["stop", "reset", "status", "abort"]


async def test_a_supervisor_without_a_recorder_is_answered() -> None:
    """Recording is optional (a supervisor stand-in need not have one): the command is still
    obeyed, answered and published."""
    sup = Sup()
    del sup.recorder
    srv = CommandServer(Stub(), sup, authenticated=False)  # type: ignore[arg-type]
    events: list[dict[str, Any]] = []
    srv._publish_event = events.append  # type: ignore[method-assign]
    r = await srv.handle("start", b'{"cycles": 1}', attachment=b"hmi")
    assert (r.ok, r.state, sup.calls) == (True, "capture", [("start", 1, "hmi")])
    assert [e["verb"] for e in events] == ["start"]


async def test_the_sender_falls_back_to_the_zenoh_source() -> None:
    srv, _, _ = server(False)
    r = await srv.handle("status", None, source_info=ZID, via="put")
    assert (r.sender, r.claimed_sender, r.via) == ("zid:abc123", "zid:abc123", "put")


async def test_an_unauthenticated_refusal_says_where_to_send() -> None:
    srv, _, _ = server(True)
    r = await srv.handle("abort", None)
    assert not r.ok and r.error == "CommandRefused"
    assert r.message == ("abort came without an authenticated identity; send it on "
                         "cell/c1/ctl/abort/<your user name>")


class SlowSup(Sup):
    def __init__(self) -> None:
        super().__init__()
        self.go = asyncio.Event()
        self.order: list[str] = []

    async def start(self, cycles: int | None = None, sender: str = "") -> str:
        self.order.append("start begins")
        await self.go.wait()
        self.order.append("start ends")
        self.state = "capture"
        return self.state

    async def stop(self, sender: str = "") -> str:
        self.order.append("stop")
        self.state = "stopping"
        return self.state

    async def reset(self, sender: str = "") -> str:
        self.order.append("reset")
        return self.state

    async def abort(self, sender: str = "") -> str:
        self.order.append("abort")
        self.state = "aborted"
        return self.state


@pytest.mark.parametrize("second", ["start", "stop", "reset"])
async def test_start_stop_and_reset_run_one_at_a_time_but_abort_never_waits(
        second: str) -> None:
    sup = SlowSup()
    srv = CommandServer(Stub(), sup, authenticated=False)  # type: ignore[arg-type]
    srv._publish_event = lambda e: None  # type: ignore[method-assign]
    first = asyncio.create_task(srv.handle("start", None))
    await asyncio.sleep(0)
    queued = asyncio.create_task(srv.handle(second, None))
    for _ in range(5):
        await asyncio.sleep(0)
    assert sup.order == ["start begins"]  # the second verb waits its turn
    r = await aio.wait_for(srv.handle("abort", None), 1)  # abort does not
    assert r.ok and sup.order == ["start begins", "abort"]
    st = await aio.wait_for(srv.handle("status", None), 1)
    assert st.ok
    sup.go.set()
    await first
    await queued
    assert sup.order[2:] == ["start ends", "start begins" if second == "start" else second,
                             *(["start ends"] if second == "start" else [])]
