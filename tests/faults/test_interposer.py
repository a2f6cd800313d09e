"""The interposer over real zenoh: two loopback networks, a stand-in device on the driver side
(a queryable with cellctl.core.bus.Service, a publisher, a liveliness token), a client on the
supervisor side using the cell's own query(); each rule changes exactly what it says."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any

import pytest

from cellctl.core import aio
from cellctl.core.bus import BusConfig, Service, free_port, open_session, query
from cellctl.core.errors import CommandRefused, DeviceTimeout
from cellctl.core.keys import Keys
from cellctl.faults.interposer import Interposer, Rule, corrupt
from drivers.messages import Ack

CELL = "ip1"
K = Keys(CELL)


@dataclass
class Net:
    ip: Interposer
    dev: Any  # the device's session (driver side)
    sup: Any  # the supervisor's session (supervisor side)
    got: list[tuple[float, bytes]]  # what the supervisor side received on arm/state
    served: list[bytes | None]  # what the device was asked


@pytest.fixture
async def net() -> AsyncIterator[Net]:
    pd, ps = free_port(), free_port()
    with open_session(BusConfig(listen=[f"tcp/127.0.0.1:{pd}"])) as dev, \
            open_session(BusConfig(listen=[f"tcp/127.0.0.1:{ps}"])) as sup, \
            open_session(BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{pd}"])) as d, \
            open_session(BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{ps}"])) as s:
        served: list[bytes | None] = []

        async def move(p: bytes | None) -> Ack:
            served.append(p)
            if p is not None:  # any payload: refused, with a typed error reply
                raise CommandRefused("no", verb="move", state="x")
            return Ack("moved", float(len(served)))

        svc = Service(dev, K.cmd("arm", "move"), move, device="arm")
        token = dev.liveliness().declare_token(K.alive("arm"))
        got: list[tuple[float, bytes]] = []
        loop = asyncio.get_running_loop()
        sub = sup.declare_subscriber(K.topic("arm", "state"), lambda smp: loop.call_soon_threadsafe(
            got.append, (time.monotonic(), smp.payload.to_bytes())))
        ip = Interposer(d, s, CELL, seed=1)
        ip.open()
        await asyncio.sleep(0.4)
        try:
            yield Net(ip, dev, sup, got, served)
        finally:
            ip.close()
            sub.undeclare()
            token.undeclare()
            svc.undeclare()


async def _publish(n: Net, payloads: list[bytes], gap: float = 0.01,
                   expect: int | None = None) -> None:
    """Publish, then wait for delivery: for ``expect`` samples (up to 10 s: a loaded host can
    hold a delayed sample past any fixed wait) and then 0.3 s more for any extra one, or 0.5 s
    when the count is not known."""
    for p in payloads:
        n.dev.put(K.topic("arm", "state"), p)
        await asyncio.sleep(gap)
    if expect is None:
        await asyncio.sleep(0.5)
        return
    deadline = time.monotonic() + 10.0
    while len(n.got) < expect and time.monotonic() < deadline:
        await asyncio.sleep(0.02)
    await asyncio.sleep(0.3)


async def _tokens(session: Any) -> set[str]:
    return await asyncio.to_thread(lambda: {str(r.ok.key_expr) for r in session.liveliness().get(
        K.alive_all, timeout=0.5) if r.ok is not None})


MSGS = [f"m{i:02d}".encode() for i in range(12)]


@pytest.mark.parametrize(("rule", "expect"), [
    (None, MSGS),
    (Rule(K.topic("arm", "state"), "drop"), []),
    (Rule(K.topic("arm", "state"), "drop", count=3), MSGS[3:]),
    (Rule(K.topic("arm", "state"), "duplicate", copies=2), [m for m in MSGS for _ in (0, 1)]),
    (Rule(K.topic("arm", "state"), "reorder", window=4, delay=0.2),
     [m for i in range(0, 12, 4) for m in reversed(MSGS[i:i + 4])]),
    (Rule(K.topic("hand", "tactile"), "drop"), MSGS),  # another key: untouched
    (Rule(K.topic("arm", "state"), "drop", plane="query"), MSGS),  # another plane: untouched
])
async def test_publication_rules(net: Net, rule: Rule | None, expect: list[bytes]) -> None:
    if rule is not None:
        net.ip.add(rule)
    await _publish(net, MSGS, expect=len(expect))
    assert [p for _, p in net.got] == expect


async def test_delay_holds_each_sample_and_keeps_the_order(net: Net) -> None:
    net.ip.add(Rule(K.topic("arm", "state"), "delay", delay=0.3))
    t0 = time.monotonic()
    await _publish(net, MSGS[:4], gap=0.0, expect=4)
    assert [p for _, p in net.got] == MSGS[:4]
    assert min(t for t, _ in net.got) - t0 >= 0.3


async def test_corrupt_flips_bits_and_only_those(net: Net) -> None:
    net.ip.add(Rule(K.topic("arm", "state"), "corrupt", bits=3))
    payload = bytes(64)
    await _publish(net, [payload])
    (_, got), = net.got
    flipped = sum(bin(a ^ b).count("1") for a, b in zip(got, payload, strict=True))
    assert len(got) == len(payload) and 1 <= flipped <= 3  # two flips may hit one bit
    import random
    assert corrupt(payload, 8, random.Random(0)) != payload and corrupt(b"", 8,
                                                                         random.Random(0)) == b""


async def test_rule_takes_effect_at_a_state_seen_on_ctl_events(net: Net) -> None:
    r = net.ip.add(Rule(K.topic("arm", "state"), "drop", at_state="approach"))
    await _publish(net, MSGS[:3])
    assert r.started_at is None
    net.sup.put(K.ctl_events, json.dumps({"kind": "transition", "target": "approach"}).encode())
    await aio.wait_for(r.started.wait(), 2)
    await _publish(net, MSGS[3:6])
    assert [p for _, p in net.got] == MSGS[:3]


async def test_rule_lasts_its_duration(net: Net) -> None:
    net.ip.add(Rule(K.topic("arm", "state"), "drop", duration=0.3))
    await _publish(net, MSGS[:2], gap=0.0)
    await asyncio.sleep(0.3)
    await _publish(net, MSGS[2:4], gap=0.0)
    assert [p for _, p in net.got] == MSGS[2:4]


async def test_queries_and_replies_cross_with_the_cells_own_query(net: Net) -> None:
    # ok and error replies come back typed, through the interposer
    ack = await query(net.sup, K.cmd("arm", "move"), None, Ack, timeout=2.0, device="arm")
    assert ack.what == "moved"

    with pytest.raises(CommandRefused):
        await query(net.sup, K.cmd("arm", "move"), Ack("x"), Ack, timeout=2.0, device="arm")


@pytest.mark.parametrize("plane", ["query", "reply"])
async def test_a_dropped_query_or_reply_is_a_timeout_at_the_callers_deadline(
        net: Net, plane: str) -> None:
    net.ip.add(Rule(K.cmd("arm", "move"), "drop", plane=plane, count=1))
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match="did not answer"):
        await query(net.sup, K.cmd("arm", "move"), None, Ack, timeout=0.6, device="arm")
    assert 0.55 <= time.monotonic() - t0 < 2.0
    assert len(net.served) == (0 if plane == "query" else 1)
    ack = await query(net.sup, K.cmd("arm", "move"), None, Ack, timeout=2.0, device="arm")
    assert ack.what == "moved"  # the next one passes


async def test_a_duplicated_query_runs_twice_on_the_device(net: Net) -> None:
    net.ip.add(Rule(K.cmd("arm", "move"), "duplicate", plane="query", count=1))
    await query(net.sup, K.cmd("arm", "move"), None, Ack, timeout=2.0, device="arm")
    await asyncio.sleep(0.2)
    assert len(net.served) == 2


async def test_replies_are_not_held_back_by_the_interposer(net: Net) -> None:
    """The caller's zenoh hands a reply over only when its query ends (default consolidation):
    the interposer must end it as soon as the device did, or it delays every command."""
    net.ip.add(Rule(K.topic("arm", "state"), "delay", delay=1.0))  # long rules elsewhere
    t0 = time.monotonic()
    for _ in range(3):
        await query(net.sup, K.cmd("arm", "move"), None, Ack, timeout=2.0, device="arm")
    # held back, each reply would reach the caller only at its 2 s deadline (≥ 6 s for three);
    # 1.5 s leaves a loaded host room (0.56 s seen in CI beside two study runs)
    assert time.monotonic() - t0 < 1.5


async def test_tokens_relay_and_a_partition_withdraws_them_after_its_lease(net: Net) -> None:
    assert K.alive("arm") in await _tokens(net.sup)
    r = net.ip.add(Rule(f"{K.root}/arm/**", "partition", lease=0.3, duration=1.0))
    await asyncio.sleep(0.15)
    assert K.alive("arm") in await _tokens(net.sup)  # within the lease: still there
    await asyncio.sleep(0.4)
    assert K.alive("arm") not in await _tokens(net.sup)
    await _publish(net, MSGS[:2], gap=0.0)
    assert net.got == []  # nothing crosses
    await asyncio.sleep(max(0.0, (r.started_at or 0) + 1.1 - time.monotonic()))
    assert K.alive("arm") in await _tokens(net.sup)  # healed


async def test_the_interposer_reports_what_it_adds(net: Net) -> None:
    await _publish(net, MSGS)
    await query(net.sup, K.cmd("arm", "move"), None, Ack, timeout=2.0, device="arm")
    st = net.ip.stats()
    assert st["counts"]["pub"] == len(MSGS) and st["counts"]["query"] == 1
    assert st["pub_ms"]["n"] == len(MSGS) and 0 <= st["pub_ms"]["p50"] < 50
