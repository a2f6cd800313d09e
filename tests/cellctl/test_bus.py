"""The zenoh bus helpers over real loopback sessions."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest
import zenoh

from cellctl.core import aio
from cellctl.core.bus import (
    PRIO_BULK,
    PRIO_CONTROL,
    Inbox,
    Liveliness,
    Service,
    decode_sample,
    error_from_reply,
    loopback_pair,
    open_session,
    query,
)
from cellctl.core.errors import DeviceTimeout, GraspError, WireError
from cellctl.core.keys import Keys
from cellctl.core.wire import ErrorReply
from drivers.messages import Ack, CaptureRequest, TactileSample


async def _settle() -> None:
    await asyncio.sleep(0.3)  # let the two sessions connect and declarations propagate


async def test_service_replies_typed_and_errors_translate() -> None:
    a, b = loopback_pair()
    with open_session(a) as sa, open_session(b) as sb:
        async def handler(payload: bytes | None) -> Ack:
            if payload is None:
                raise GraspError("slipped: raise the threshold", finger=2)
            return Ack(Ack.decode(payload).what + "!")

        svc = Service(sa, "cell/t/hand/cmd/x", handler, device="hand")
        await _settle()
        assert (await query(sb, "cell/t/hand/cmd/x", Ack("hi"), Ack, timeout=3,
                            device="hand")).what == "hi!"
        with pytest.raises(GraspError) as ei:
            await query(sb, "cell/t/hand/cmd/x", None, Ack, timeout=3, device="hand")
        assert ei.value.finger == 2 and ei.value.device == "hand"  # type: ignore[attr-defined]
        # a garbage payload: the handler's decode raises WireError → a typed error reply
        # (zenoh's reply_err), not a hang and not an ordinary reply
        def raw_get() -> bytes:
            for r in sb.get("cell/t/hand/cmd/x", payload=b"garbage", timeout=3):
                assert r.ok is None and r.err is not None
                return bytes(r.err.payload.to_bytes())
            return b""

        err = error_from_reply(await asyncio.to_thread(raw_get), "hand")
        assert isinstance(err, WireError) and "bad magic" in err.message
        svc.undeclare()


async def test_query_without_server_times_out_clearly() -> None:
    a, _ = loopback_pair()
    with open_session(a) as sa, pytest.raises(DeviceTimeout, match="did not answer"):
        await query(sa, "cell/t/arm/cmd/move", None, Ack, timeout=0.3, device="arm")


async def test_a_query_nobody_answers_in_time_is_a_timeout_not_a_bad_reply() -> None:
    """The queryable holds the query (a reply that never comes): zenoh ends it with its own
    error reply at the deadline, which must read as a timeout, not as the device's answer."""
    a, b = loopback_pair()
    with open_session(a) as sa, open_session(b) as sb:
        held: list[Any] = []
        qbl = sa.declare_queryable("cell/t/arm/cmd/move", held.append)
        await _settle()
        with pytest.raises(DeviceTimeout, match="did not answer"):
            await query(sb, "cell/t/arm/cmd/move", None, Ack, timeout=0.3, device="arm")
        assert held, "the query never reached the queryable"
        qbl.undeclare()


async def test_inbox_hands_samples_to_loop_and_bounds_memory() -> None:
    a, b = loopback_pair()
    with open_session(a) as sa, open_session(b) as sb:
        inbox = Inbox(sb, "cell/t/hand/tactile", maxsize=4)
        await _settle()
        for i in range(10):
            s = TactileSample(float(i), i, np.zeros((3, 9), np.float32), np.zeros((3, 9), bool),
                              np.zeros(3, np.float32))
            sa.put("cell/t/hand/tactile", s.encode())
        await asyncio.sleep(0.5)
        got = [decode_sample(inbox.queue.get_nowait(), TactileSample).seq
               for _ in range(inbox.queue.qsize())]
        assert len(got) == 4 and got[-1] == 9 and inbox.dropped == 6


async def test_liveliness_sees_token_come_and_go() -> None:
    a, b = loopback_pair()
    with open_session(a) as sa, open_session(b) as sb:
        watch = Liveliness(sb, "cell/t/*/alive")
        await _settle()
        token = sa.liveliness().declare_token("cell/t/arm/alive")
        assert await aio.wait_for(watch.queue.get(), 3) == ("cell/t/arm/alive", True)
        token.undeclare()
        assert await aio.wait_for(watch.queue.get(), 3) == ("cell/t/arm/alive", False)


async def test_many_queries_in_flight_do_not_starve_each_other() -> None:
    """Queries hold no threads while they wait: 40 slow ones at once all get their answer."""
    a, b = loopback_pair()
    with open_session(a) as sa, open_session(b) as sb:
        async def slow(payload: bytes | None) -> Ack:
            await asyncio.sleep(0.5)
            return Ack(Ack.decode(payload or b"").what)

        svc = Service(sa, "cell/t/arm/cmd/slow", slow, device="arm")
        await _settle()
        replies = await asyncio.gather(*(
            query(sb, "cell/t/arm/cmd/slow", Ack(str(i)), Ack, timeout=3.0, device="arm")
            for i in range(40)))
        assert sorted(int(r.what) for r in replies) == list(range(40))
        svc.undeclare()


async def test_an_error_sent_as_an_ordinary_reply_is_a_wire_error() -> None:
    """Errors travel as zenoh error replies; an ErrorReply in an ok reply is a peer that does not
    speak the protocol, and says so (no searching the bytes for a type name)."""
    a, b = loopback_pair()
    with open_session(a) as sa, open_session(b) as sb:
        def answer(q: zenoh.Query) -> None:
            q.reply(q.key_expr, ErrorReply("GraspError", "slipped", {}).encode())

        qbl = sa.declare_queryable("cell/t/hand/cmd/y", answer)
        await _settle()
        with pytest.raises(WireError, match="expected a Ack message, got ErrorReply"):
            await query(sb, "cell/t/hand/cmd/y", None, Ack, timeout=3, device="hand")
        qbl.undeclare()


@pytest.mark.parametrize("priority", [PRIO_BULK, PRIO_CONTROL])
async def test_a_reply_travels_at_its_query_priority(priority: zenoh.Priority) -> None:
    """The zenoh (>= 1.10) behaviour the capture priority rests on (docs/architecture.md)."""
    a, b = loopback_pair()
    with open_session(a) as sa, open_session(b) as sb:
        async def handler(payload: bytes | None) -> Ack:
            return Ack("frame")

        svc = Service(sa, "cell/t/camera/cmd/capture", handler, device="camera")
        await _settle()

        def raw_get() -> zenoh.Priority:
            for r in sb.get("cell/t/camera/cmd/capture", timeout=3, priority=priority):
                assert r.ok is not None
                return r.ok.priority
            raise AssertionError("no reply")

        assert await asyncio.to_thread(raw_get) == priority
        svc.undeclare()


async def test_the_camera_is_queried_at_the_bulk_priority(monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    """A depth frame asked for at REAL_TIME would travel above tactile; the client asks for
    captures and references at PRIO_BULK, device commands at PRIO_CONTROL."""
    from drivers import clients
    from drivers.messages import DepthFrame

    seen: list[tuple[str, zenoh.Priority]] = []
    real_query = clients.query

    async def spy(session: zenoh.Session, key: str, request: Any, *args: Any, **kw: Any
                  ) -> Any:
        what = type(request).__name__ if request is not None else key
        if isinstance(request, CaptureRequest) and request.reference:
            what = "reference"
        seen.append((what, kw.get("priority", PRIO_CONTROL)))
        return await real_query(session, key, request, *args, **kw)

    monkeypatch.setattr(clients, "query", spy)
    a, b = loopback_pair()
    with open_session(a) as sa, open_session(b) as sb:
        async def capture(payload: bytes | None) -> DepthFrame:
            req = CaptureRequest.decode(payload or b"")
            return DepthFrame(stamp=0.0, seq=1, depth=np.zeros((4, 4), np.uint16),
                              reference=req.reference)

        async def ack(payload: bytes | None) -> Ack:
            return Ack("ok")

        svcs = [Service(sa, "cell/t/camera/cmd/capture", capture, device="camera"),
                Service(sa, "cell/t/hand/cmd/hand", ack, device="hand")]
        await _settle()
        cam = clients.CameraClient(sb, Keys("t"))
        await cam.capture()
        await cam.reference()
        await clients.HandClient(sb, Keys("t")).open()
        assert seen == [("CaptureRequest", PRIO_BULK), ("reference", PRIO_BULK),
                        ("HandCommand", PRIO_CONTROL)]
        for svc in svcs:
            svc.undeclare()
