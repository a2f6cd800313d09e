"""The driver nodes over real loopback zenoh sessions, talked to through the pinned clients."""

from __future__ import annotations

import asyncio
import contextlib
import re
from collections.abc import AsyncIterator, Callable, Sequence
from typing import Any
from unittest import mock

import numpy as np
import pytest
import zenoh

from cellctl.core import aio
from cellctl.core.bus import BusConfig, Liveliness, free_port, open_session
from cellctl.core.clock import WallClock
from cellctl.core.config import from_dict
from cellctl.core.errors import CellError, CommandRefused, DeviceError, ProtectiveStop, WireError
from cellctl.core.keys import Keys
from drivers.clients import ArmClient, CameraClient, HandClient
from drivers.denso.node import ArmNode, ArmNodeConfig
from drivers.kinect.node import CameraNode, CameraNodeConfig
from drivers.messages import (
    Ack,
    CloseCommand,
    CloseResult,
    HandCommand,
    MoveCommand,
)
from drivers.node import Node, serve
from drivers.reflex.node import HandNode
from drivers.simcell import run_sim
from tests.drivers.node_fakes import FakeArm, FakeCamera, PhysHand

DOWN = np.diag([1.0, -1.0, -1.0])


@contextlib.asynccontextmanager
async def running(make: Callable[[zenoh.Session], Sequence[Node]], cell: str = "t",
                  expect: Sequence[str] = ()) -> AsyncIterator[tuple[zenoh.Session, list[Node]]]:
    """Serve nodes on a listening session; yield a connected client session once every
    expected device's liveliness token is visible from it."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    stop = asyncio.Event()
    nodes: list[Node] = []
    task = asyncio.create_task(serve(BusConfig(listen=[ep]), make, stop, nodes.extend))
    try:
        with open_session(BusConfig(connect=[ep])) as client:
            watch = Liveliness(client, f"cell/{cell}/*/alive")
            seen: set[str] = set()
            while not set(expect) <= seen:
                key, alive = await aio.wait_for(watch.queue.get(), 5)
                if alive:
                    seen.add(key.split("/")[2])
            await asyncio.sleep(0.1)  # queryables propagate alongside the tokens
            yield client, nodes
            watch.undeclare()
    finally:
        stop.set()
        await aio.wait_for(task, 5)


def arm_cell(arm: FakeArm, cell: str = "t") -> Callable[[zenoh.Session], Sequence[Node]]:
    return lambda s: [ArmNode(s, Keys(cell), arm, arm.clock)]


def move(z: float, speed: float = 200.0) -> MoveCommand:
    return MoveCommand(np.array([350.0, 100.0, z]), DOWN, speed=speed)


async def raw_query(session: zenoh.Session, key: str, payload: bytes | None) -> CellError:
    """Send raw bytes; return the typed error the node replied with."""
    from cellctl.core.bus import error_from_reply

    def get() -> bytes:
        for r in session.get(key, payload=payload, timeout=3):
            sample = r.ok if r.ok is not None else r.err
            assert sample is not None
            return bytes(sample.payload.to_bytes())
        raise AssertionError("no reply")

    return error_from_reply(await asyncio.to_thread(get), key.split("/")[2])


# ------------------------------------------------------------------ arm

async def test_arm_moves_and_streams_state_while_moving() -> None:
    arm = FakeArm(WallClock())
    async with running(arm_cell(arm), expect=["arm"]) as (client, _):
        c = ArmClient(client, Keys("t"))
        states = c.states(maxsize=256)
        st = await c.move(move(390.0))  # 60 mm at 200 mm/s = 0.3 s
        await asyncio.sleep(0.1)
        got = [ArmClient.decode(states.queue.get_nowait()) for _ in range(states.queue.qsize())]
    assert st.position[2] == pytest.approx(390.0) and not st.moving
    moving = [s for s in got if s.moving]
    assert len(moving) >= 5  # ~50 Hz over 0.3 s gives ~15
    zs = [s.position[2] for s in moving]
    assert zs == sorted(zs, reverse=True)  # the stream follows the motion down
    assert got[-1].position[2] == pytest.approx(390.0) and not got[-1].moving
    seqs = [s.seq for s in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


async def test_arm_stop_during_move_fails_the_move() -> None:
    arm = FakeArm(WallClock())
    async with running(arm_cell(arm), expect=["arm"]) as (client, _):
        c = ArmClient(client, Keys("t"))
        pending = asyncio.create_task(c.move(move(150.0, speed=100.0)))  # 3 s
        await asyncio.sleep(0.3)
        assert arm.moving
        await aio.wait_for(c.stop(), 2)
        with pytest.raises(DeviceError) as ei:
            await aio.wait_for(pending, 2)
    assert ei.value.context.get("reason") == "stopped"
    assert 300.0 < arm.position[2] < 450.0  # halted part-way


async def test_arm_protective_stop_is_typed_and_reset_clears_it() -> None:
    arm = FakeArm(WallClock())
    async with running(arm_cell(arm), expect=["arm"]) as (client, _):
        c = ArmClient(client, Keys("t"))
        with pytest.raises(ProtectiveStop):
            await c.move(move(-10.0))
        with pytest.raises(ProtectiveStop, match="reset"):
            await c.move(move(400.0))
        await c.reset()
        st = await c.move(move(440.0))
    assert st.position[2] == pytest.approx(440.0)


def _invalid(msg: Any) -> bytes:
    """Encode a message skipping its own validation (what a buggy or hostile sender sends)."""
    with mock.patch.object(type(msg), "validate", lambda self: None):
        return bytes(msg.encode())


BAD_PAYLOADS = [
    ("arm", "move", b"\x00garbage", "bad magic"),
    ("arm", "move", Ack("hi").encode(), "expected a MoveCommand"),
    ("arm", "move", _invalid(MoveCommand(np.zeros(3), DOWN, speed=-5.0)), "speed"),
    ("arm", "move", _invalid(MoveCommand(np.zeros(3), np.eye(3) * 2)), "orthonormal"),
    ("arm", "move", None, "needs a MoveCommand"),
    ("hand", "close", b"CZ\x01\xff\xff\xff\x00", "header length"),
    ("hand", "close", _invalid(CloseCommand(np.array([50.0, 20, 20]), ceiling=40.0)),
     "below the ceiling"),
    ("hand", "close", _invalid(CloseCommand(np.array([20.0, 20.0]), ceiling=80.0)),
     "shape"),
    ("hand", "close", HandCommand("open").encode(), "expected a CloseCommand"),
    ("hand", "hand", _invalid(HandCommand("jump")), "verb"),
    ("hand", "hand", _invalid(HandCommand("preshape", preshape=float("nan"))), "preshape"),
    ("hand", "hand", None, "needs a HandCommand"),
    ("hand", "hand", _invalid(HandCommand("ease")), "goes with the verb ease"),
    ("hand", "hand", _invalid(HandCommand("open", ease=[0.1, 0.0, 0.0])), "only with it"),
    ("hand", "hand", _invalid(HandCommand("ease", ease=[-0.1, 0.0, 0.0])), "ease must be >="),
    ("hand", "hand", _invalid(HandCommand("ease", ease=[0.1, 0.0])), "list of 3"),
    ("camera", "capture", b"CZ\x01\x02\x00\x00\x00{}", "header"),
    ("camera", "capture", Ack().encode(), "expected a CaptureRequest"),
]


async def test_bad_payloads_get_typed_errors_naming_the_problem() -> None:
    clock = WallClock()

    def make(s: zenoh.Session) -> list[Node]:
        k = Keys("t")
        return [ArmNode(s, k, FakeArm(clock), clock), HandNode(s, k, PhysHand(clock=clock), clock),
                CameraNode(s, k, FakeCamera(clock), clock)]

    async with running(make, expect=["arm", "hand", "camera"]) as (client, _):
        # one at a time: concurrent blocking gets in this process would take every worker
        # thread of the default executor the Services reply from (bus.query/Service share it)
        errs = [await raw_query(client, f"cell/t/{dev}/cmd/{verb}", payload)
                for dev, verb, payload, _ in BAD_PAYLOADS]
        for (dev, verb, _, needle), err in zip(BAD_PAYLOADS, errs, strict=True):
            assert isinstance(err, WireError), (dev, verb, err)
            assert needle in err.message, (dev, verb, err.message)
            assert err.context["device"] == dev
        # the nodes are unharmed: a good command still works
        await ArmClient(client, Keys("t")).move(move(440.0))


# ------------------------------------------------------------------ hand

async def test_hand_close_over_the_bus_publishes_tactile_and_the_result() -> None:
    clock = WallClock()
    hand = PhysHand(clock=clock, contact_at=(0.3, 0.6, 0.9))
    async with running(lambda s: [HandNode(s, Keys("t"), hand, clock)],
                       expect=["hand"]) as (client, nodes):
        c = HandClient(client, Keys("t"))
        tactile = c.tactile()
        from cellctl.core.bus import Inbox

        res_inbox = Inbox(client, "cell/t/hand/close_result")
        await asyncio.sleep(0.1)
        cmd = CloseCommand(np.array([15.0, 15.0, 15.0]), ceiling=60.0, speed=1.5,
                           final_speed=0.3, preshape=0.2)
        result = await c.close_until(cmd)
        await asyncio.sleep(0.15)
        samples = [HandClient.decode(tactile.queue.get_nowait())
                   for _ in range(tactile.queue.qsize())]
        published = CloseResult.decode((await aio.wait_for(res_inbox.get(), 2))
                                       .payload.to_bytes())
        await c.preshape(0.6)
        await c.stop()
        await c.open()
        with pytest.raises(WireError):
            await c.command(HandCommand("preshape", preshape=5.0))
    assert result.reason == "threshold" and result.finger == 0
    assert np.all(result.spt <= result.peak_after_stop + 1e-9)
    assert published.seq == result.seq and np.array_equal(published.pressure, result.pressure)
    # the stopping sample went out on hand/tactile too, with the values the result reports
    by_seq = {s.seq: s for s in samples}
    assert result.seq in by_seq
    np.testing.assert_array_equal(by_seq[result.seq].pressure, result.pressure)
    assert any(s.closing for s in samples) and not samples[-1].closing
    # ~40 Hz: no gap in the sequence numbers over loopback
    seqs = [s.seq for s in samples]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    verbs = [e[0] for e in hand.events if e[0] != "read"]
    assert verbs[:2] == ["position", "velocity"] and "stop" in verbs
    cmds = [e for e in hand.events if e[0] != "read"]
    # preshape kept the flex and set 0.6; stop; open = stop, then flex 0 at the preshape
    # reached by then
    assert cmds[-4][0] == "position" and cmds[-4][2] == pytest.approx(0.6)
    assert cmds[-3] == cmds[-2] == ("stop",)
    assert cmds[-1][:2] == ("position", (0.0, 0.0, 0.0))
    assert isinstance(nodes[0], HandNode) and nodes[0].published >= len(samples)


async def test_hand_eases_each_finger_from_where_it_is_and_only_while_holding() -> None:
    """The grip guard's verb: per finger, opening only, preshape kept; refused while the edge
    closes and once the hand was told to open (a stale flex would curl the fingers back)."""
    clock = WallClock()
    hand = PhysHand(clock=clock, contact_at=(0.3, 0.6, 0.9))
    async with running(lambda s: [HandNode(s, Keys("t"), hand, clock)],
                       expect=["hand"]) as (client, nodes):
        c = HandClient(client, Keys("t"))
        node = nodes[0]
        assert isinstance(node, HandNode)
        slow = CloseCommand(np.array([15.0, 15.0, 15.0]), ceiling=60.0, speed=0.05,
                            timeout=2.0, preshape=0.2)
        closing = asyncio.create_task(c.close_until(slow))
        await asyncio.sleep(0.2)
        with pytest.raises(CommandRefused, match="while the hand is closing"):
            await c.ease([0.1, 0.1, 0.1])
        await c.stop()
        await closing
        await asyncio.sleep(0.1)  # at rest: the flex the node eases from stays put
        assert node.bridge.latest is not None
        flex = [float(f) for f in node.bridge.latest.flex]
        pre = float(node.bridge.latest.preshape)
        await c.ease([0.1, 0.0, 5e-3])
        last = [e for e in hand.events if e[0] != "read"][-1]
        assert last[0] == "position" and last[2] == pytest.approx(pre)
        assert last[1] == pytest.approx((max(0.0, flex[0] - 0.1), flex[1],
                                         max(0.0, flex[2] - 5e-3)), abs=1e-6)
        await c.open()
        with pytest.raises(CommandRefused, match="told to open"):
            await c.ease([0.1, 0.1, 0.1])
        await c.preshape(0.3, flex=0.4)  # holding again (a new pre-curl): allowed again
        await c.ease([0.0, 0.0, 0.0])


async def test_hand_refuses_a_second_close_with_a_typed_error() -> None:
    clock = WallClock()
    hand = PhysHand(clock=clock, contact_at=(3.0, 3.0, 3.0))  # never touches
    async with running(lambda s: [HandNode(s, Keys("t"), hand, clock)],
                       expect=["hand"]) as (client, _):
        c = HandClient(client, Keys("t"))
        cmd = CloseCommand(np.array([15.0, 15.0, 15.0]), ceiling=60.0, speed=0.1, timeout=0.6)
        first = asyncio.create_task(c.close_until(cmd))
        await asyncio.sleep(0.2)
        with pytest.raises(CommandRefused, match="already closing"):
            await c.close_until(cmd)
        assert (await first).reason == "timeout"


# ------------------------------------------------------------------ camera

async def test_camera_capture_reference_and_stream() -> None:
    clock = WallClock()
    cam = FakeCamera(clock)
    cfg = CameraNodeConfig(stream_rate=20.0)
    async with running(lambda s: [CameraNode(s, Keys("t"), cam, clock, cfg)],
                       expect=["camera"]) as (client, _):
        c = CameraClient(client, Keys("t"))
        from cellctl.core.bus import Inbox

        stream = Inbox(client, "cell/t/camera/depth", maxsize=64)
        frame = await c.capture()
        ref = await c.reference()
        nocolor = await c.capture(color=False)
        await asyncio.sleep(0.5)
        streamed = stream.queue.qsize()
    assert frame.depth.shape == (424, 512) and not frame.reference and frame.color_jpeg.size
    assert ref.reference and int(ref.depth[210, 260]) == 1100
    assert nocolor.color_jpeg.size == 0
    assert 4 <= streamed <= 14  # 20 Hz for ~0.5 s


# ------------------------------------------------------------------ two cells, one network

async def test_two_cells_on_one_network_do_not_hear_each_other() -> None:
    clock = WallClock()
    arm_a, arm_b = FakeArm(clock), FakeArm(clock)
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    stop = asyncio.Event()
    # one network: a zenoh router (as between the cells of a plant), everyone its client (peers
    # do not forward for other peers)
    with contextlib.ExitStack() as stack:
        stack.enter_context(open_session(BusConfig(mode="router", listen=[ep])))
        ta = asyncio.create_task(serve(BusConfig(mode="client", connect=[ep]),
                                       lambda s: [ArmNode(s, Keys("a"), arm_a, clock)], stop))
        tb = asyncio.create_task(serve(BusConfig(mode="client", connect=[ep]),
                                       lambda s: [ArmNode(s, Keys("b"), arm_b, clock)], stop))
        await _two_cells(ep, stop, ta, tb)
    assert len(arm_a.moves) == 1 and arm_b.moves == []
    assert arm_b.position[2] == 450.0 and arm_a.position[2] == pytest.approx(380.0)


async def _two_cells(ep: str, stop: asyncio.Event, ta: asyncio.Task[None],
                     tb: asyncio.Task[None]) -> None:
    try:
        with open_session(BusConfig(mode="client", connect=[ep])) as client:
            watch = Liveliness(client, "cell/**")
            seen: set[str] = set()
            while len(seen) < 2:
                key, _ = await aio.wait_for(watch.queue.get(), 5)
                seen.add(key)
            assert seen == {"cell/a/arm/alive", "cell/b/arm/alive"}
            await asyncio.sleep(0.1)
            states_b = ArmClient(client, Keys("b")).states()
            await asyncio.sleep(0.7)  # past b's idle heartbeat: we do hear b's own stream
            heard_b = 0
            while not states_b.queue.empty():
                states_b.queue.get_nowait()
                heard_b += 1
            assert heard_b >= 1
            a = ArmClient(client, Keys("a"))
            await a.move(move(380.0))
            await a.stop()
            moving_b = [ArmClient.decode(states_b.queue.get_nowait())
                        for _ in range(states_b.queue.qsize())]
    finally:
        stop.set()
        await aio.wait_for(asyncio.gather(ta, tb), 5)
    assert moving_b == [] or not any(s.moving for s in moving_b)


# ------------------------------------------------------------------ lifecycle

async def test_backend_start_and_close_bracket_the_node() -> None:
    clock = WallClock()
    cam = FakeCamera(clock)
    async with running(lambda s: [CameraNode(s, Keys("t"), cam, clock)], expect=["camera"]):
        assert cam.started and not cam.closed
    assert cam.closed


async def test_a_node_whose_loop_dies_goes_down_and_serve_says_why() -> None:
    clock = WallClock()

    class BrokenArm(FakeArm):
        def state(self) -> Any:
            raise RuntimeError("encoder bus fault")

    arm = BrokenArm(clock)
    with pytest.raises(DeviceError, match=r"arm node failed.*encoder bus fault"):
        await aio.wait_for(serve(BusConfig(listen=[f"tcp/127.0.0.1:{free_port()}"]),
                                     lambda s: [ArmNode(s, Keys("t"), arm, clock)]), 5)
    assert arm.closed


def test_node_configs_name_bad_fields() -> None:
    from cellctl.core.errors import ConfigError

    with pytest.raises(ConfigError, match=re.escape("arm.node.state_rate")):
        ArmNodeConfig(state_rate=0)
    with pytest.raises(ConfigError, match=re.escape("camera.node.stream_rate")):
        CameraNodeConfig(stream_rate=100)
    with pytest.raises(ConfigError, match=re.escape("arm.node.bogus")):
        ArmNodeConfig.from_options({"bogus": 1})


# ------------------------------------------------------------------ cellctl sim / driver

async def test_simcell_serves_all_three_devices_from_one_process() -> None:
    clock = WallClock()
    backends = {"arm": FakeArm(clock), "hand": PhysHand(clock=clock),
                "camera": FakeCamera(clock)}
    cfg = from_dict({"cell": {"cell_id": "simtest"},
                     "camera": {"node": {"stream_rate": 5.0}}})
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    stop = asyncio.Event()
    task = asyncio.create_task(run_sim(cfg, listen=[ep], stop=stop, clock=clock,
                                       backends=backends))
    try:
        with open_session(BusConfig(connect=[ep])) as client:
            watch = Liveliness(client, "cell/simtest/*/alive")
            seen: set[str] = set()
            while len(seen) < 3:
                key, _ = await aio.wait_for(watch.queue.get(), 5)
                seen.add(key)
            await asyncio.sleep(0.1)
            k = Keys("simtest")
            st = await ArmClient(client, k).move(move(430.0))
            await HandClient(client, k).preshape(0.3)
            frame = await CameraClient(client, k).capture()
    finally:
        stop.set()
        await aio.wait_for(task, 5)
    assert seen == {f"cell/simtest/{d}/alive" for d in ("arm", "hand", "camera")}
    assert st.position[2] == pytest.approx(430.0) and frame.depth.shape == (424, 512)
    assert all(b.closed for b in backends.values())  # type: ignore[attr-defined]


def test_cli_unknown_backend_lists_the_known_ones(capsys: pytest.CaptureFixture[str],
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    from cellctl.cli import main
    from cellctl.core import log
    from drivers.base import REGISTRY

    # structlog is global: bound to capsys's stream it would write to a closed file later
    monkeypatch.setattr(log, "configure", lambda *a, **k: None)

    assert main(["driver", "hand", "--backend", "nonesuch"]) == 2
    err = capsys.readouterr().err
    assert "nonesuch" in err and "known hand backends" in err
    for name in REGISTRY.names("hand"):
        assert name in err
    assert main(["driver", "gripper"]) == 2
    assert "unknown device 'gripper'" in capsys.readouterr().err



def test_driver_bus_precedence_bus_then_node_table_then_command_line() -> None:
    from drivers.cli import driver_bus

    cfg = from_dict({"bus": {"listen": ["tcp/0.0.0.0:7447"], "connect": ["tcp/10.0.0.1:7447"]},
                     "arm": {"backend": "bcap", "node": {"listen": [],
                                                        "connect": ["tcp/127.0.0.1:7447"]}}})
    bus = driver_bus(cfg, "arm")
    assert bus.listen == [] and bus.connect == ["tcp/127.0.0.1:7447"]
    assert driver_bus(cfg, "camera").listen == ["tcp/0.0.0.0:7447"]
    cli = driver_bus(cfg, "arm", listen=["tcp/127.0.0.1:9000"], connect=None)
    assert cli.listen == ["tcp/127.0.0.1:9000"] and cli.connect == ["tcp/127.0.0.1:7447"]
    from cellctl.core.errors import ConfigError

    bad = from_dict({"hand": {"node": {"connect": "tcp/127.0.0.1:1"}}})
    with pytest.raises(ConfigError, match=re.escape("hand.node.connect")):
        driver_bus(bad, "hand")


async def test_run_driver_builds_backend_and_node_from_the_config(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from drivers.base import REGISTRY, BackendContext
    from drivers.cli import run_driver

    made: list[tuple[dict[str, Any], BackendContext]] = []

    def factory(options: dict[str, Any], ctx: BackendContext) -> FakeArm:
        made.append((options, ctx))
        return FakeArm(ctx.clock)

    # a throw-away backend name, removed again after the test (other suites list the names)
    monkeypatch.setitem(REGISTRY._factories, ("arm", "test-fake"), factory)
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = from_dict({"cell": {"cell_id": "drv"},
                     "arm": {"backend": "test-fake", "host": "192.0.2.1",
                             "node": {"state_rate": 20.0, "connect": [], "listen": [ep]}}})
    stop = asyncio.Event()
    nodes: list[Node] = []
    task = asyncio.create_task(run_driver(cfg, "arm", stop=stop, ready=nodes.extend))
    try:
        with open_session(BusConfig(connect=[ep])) as client:
            watch = Liveliness(client, "cell/drv/*/alive")
            assert await aio.wait_for(watch.queue.get(), 5) == ("cell/drv/arm/alive", True)
            await asyncio.sleep(0.1)
            st = await ArmClient(client, Keys("drv")).move(move(420.0))
    finally:
        stop.set()
        await aio.wait_for(task, 5)
    assert st.position[2] == pytest.approx(420.0)
    options, ctx = made[0]
    assert options == {"host": "192.0.2.1"} and ctx.world is None and ctx.cell_id == "drv"
    assert isinstance(nodes[0], ArmNode) and nodes[0].cfg.state_rate == 20.0


async def test_cellctl_sim_over_the_shared_world_grasps_a_lettuce() -> None:
    """The whole chain on the real sim world: truth from the sim node, depth sees the head,
    the teacher's intended grasp closes to its threshold at the edge and the lift holds."""
    pytest.importorskip("drivers.sim.backends")
    from cellctl.core.bus import query
    from drivers.sim.teacher import SimTeacher
    from drivers.sim.world import World
    from drivers.simcell import SceneRequest, SimScene

    options = {"seed": 11}
    cfg = from_dict({"cell": {"cell_id": "sw"}, "sim": options})
    ep = f"tcp/127.0.0.1:{free_port()}"
    stop = asyncio.Event()
    # wall time: a sim hand sample costs milliseconds, faster rates fall behind on this machine
    task = asyncio.create_task(run_sim(cfg, rate=1.0, listen=[ep], stop=stop))
    k = Keys("sw")
    try:
        with open_session(BusConfig(connect=[ep])) as client:
            watch = Liveliness(client, "cell/sw/*/alive")
            seen: set[str] = set()
            while len(seen) < 4:
                key, _ = await aio.wait_for(watch.queue.get(), 10)
                seen.add(key.split("/")[2])
            await asyncio.sleep(0.1)
            first = await query(client, k.cmd("sim", "truth"), None, SimScene, timeout=5,
                                device="sim")
            scene = await query(client, k.cmd("sim", "scene"), SceneRequest(lettuce_index=3),
                                SimScene, timeout=5, device="sim")
            cam = CameraClient(client, k)
            ref = await cam.reference()
            frame = await cam.capture()
            truth = scene.to_truth(World.from_options(options))
            plan = SimTeacher(seed=1).intended(truth)
            arm, hand = ArmClient(client, k), HandClient(client, k)
            await hand.preshape(plan.pre)
            above = plan.position + np.array([0.0, 0.0, 120.0])
            await arm.move(MoveCommand(above, plan.rotation, speed=600.0))
            await arm.move(MoveCommand(plan.position, plan.rotation, speed=200.0))
            result = await hand.close_until(CloseCommand(
                thresholds=plan.spt, ceiling=100.0, speed=1.0, final_speed=0.3,
                flex_start=plan.f, timeout=6.0))
            lift = above + np.array([0.0, 0.0, 60.0])
            await arm.move(MoveCommand(lift, plan.rotation, speed=250.0))
            after = await query(client, k.cmd("sim", "truth"), None, SimScene, timeout=5,
                                device="sim")
    finally:
        stop.set()
        await aio.wait_for(task, 10)
    assert seen == {"arm", "hand", "camera", "sim"}
    assert first.scene == 1 and first.state == "on_table"
    assert scene.scene == 2 and scene.lettuce_index == 3
    # the head stands out of the reference by tens of mm somewhere in the image
    valid = (ref.depth > 0) & (frame.depth > 0)
    height = ref.depth.astype(int) - frame.depth.astype(int)
    assert np.count_nonzero(valid & (height > 40)) > 200
    assert result.reason == "threshold", result
    k_ = result.finger
    assert result.spt[k_] >= plan.spt[k_]
    assert float(result.pressure.max()) < 100.0 and after.peak_pressure < 100.0
    assert after.state == "held", after


async def test_auto_scene_places_a_new_head_after_the_verification_capture() -> None:
    from drivers.simcell import AutoSceneCamera

    class World:
        def __init__(self) -> None:
            self.scene, self.state = 0, "none"

        def new_scene(self) -> None:
            self.scene += 1
            self.state = "on_table"

    world = World()
    cam = AutoSceneCamera(FakeCamera(WallClock()), world)
    await cam.capture()  # empty table → a first head
    assert (world.scene, world.state) == (1, "on_table")
    await cam.capture()
    world.state = "held"
    await cam.capture()
    world.state = "placed"
    await cam.reference()  # references do not count
    await cam.capture()  # the verification still sees the placed head
    assert world.scene == 1
    await cam.capture()  # the next cycle's capture gets a new one
    assert (world.scene, world.state) == (2, "on_table")
    world.state = "on_table"  # a slip leaves the head in the pick area: retried, not replaced
    await cam.capture()
    await cam.capture()
    assert world.scene == 2


async def test_camera_stream_survives_missed_frames() -> None:
    from cellctl.core.bus import Inbox
    from cellctl.core.errors import DeviceTimeout

    clock = WallClock()

    class FlakyCamera(FakeCamera):
        async def capture(self, color: bool = True) -> Any:
            self.captures += 1
            if 2 <= self.captures <= 4:
                raise DeviceTimeout("no frame", device="camera")
            return await super().capture(color)

    cam = FlakyCamera(clock)
    cfg = CameraNodeConfig(stream_rate=20.0)
    async with running(lambda s: [CameraNode(s, Keys("t"), cam, clock, cfg)],
                       expect=["camera"]) as (client, nodes):
        stream = Inbox(client, "cell/t/camera/depth", maxsize=64)
        await asyncio.sleep(0.6)
        frame = await CameraClient(client, Keys("t")).capture()
        got = stream.queue.qsize()
        assert not nodes[0].failed.is_set()
    assert cam.captures >= 8 and got >= 3 and frame.depth.shape == (424, 512)


async def test_shutdown_mid_close_and_mid_move_brings_motion_to_rest() -> None:
    clock = WallClock()
    hand = PhysHand(clock=clock, contact_at=(3.0, 3.0, 3.0))  # never touches
    arm = FakeArm(clock)
    ep = f"tcp/127.0.0.1:{free_port()}"
    stop = asyncio.Event()
    task = asyncio.create_task(serve(BusConfig(listen=[ep]), lambda s: [
        HandNode(s, Keys("t"), hand, clock), ArmNode(s, Keys("t"), arm, clock)], stop))
    with open_session(BusConfig(connect=[ep])) as client:
        watch = Liveliness(client, "cell/t/*/alive")
        for _ in range(2):
            await aio.wait_for(watch.queue.get(), 5)
        await asyncio.sleep(0.1)
        k = Keys("t")
        closing = asyncio.create_task(HandClient(client, k).close_until(
            CloseCommand(np.array([15.0, 15.0, 15.0]), ceiling=60.0, speed=0.2, timeout=10.0),
            timeout=3.0))
        moving = asyncio.create_task(ArmClient(client, k).move(move(150.0, speed=50.0),
                                                               timeout=3.0))
        await asyncio.sleep(0.4)
        assert arm.moving and any(e[0] == "velocity" for e in hand.events)
        stop.set()
        await aio.wait_for(task, 5)
        for pending in (closing, moving):
            with pytest.raises(DeviceError):
                await aio.wait_for(pending, 5)
    kinds = [e[0] for e in hand.events if e[0] != "read"]
    assert kinds[-1] == "stop"  # the last word to the hand was stop
    assert not arm.moving and arm.position[2] > 150.0 and hand.closed and arm.closed


async def test_sim_cell_runs_in_the_background_and_shares_its_world() -> None:
    pytest.importorskip("drivers.sim.backends")
    from cellctl.core.bus import query
    from drivers.simcell import SimScene, sim_cell

    cfg = from_dict({"cell": {"cell_id": "emb"}, "sim": {"seed": 5}})
    async with sim_cell(cfg, rate=2.0) as cell:
        with open_session(BusConfig(connect=list(cell.bus.listen))) as client:
            watch = Liveliness(client, "cell/emb/*/alive")
            seen: set[str] = set()
            while len(seen) < 4:
                key, _ = await aio.wait_for(watch.queue.get(), 10)
                seen.add(key)
            await asyncio.sleep(0.1)
            k = Keys("emb")
            before = await query(client, k.cmd("sim", "truth"), None, SimScene, timeout=5,
                                 device="sim")
            cell.world.new_scene(lettuce_index=4)  # the host drives the same world
            after = await query(client, k.cmd("sim", "truth"), None, SimScene, timeout=5,
                                device="sim")
            state = await ArmClient(client, k).move(move(430.0))
        nodes = list(cell.nodes)
    assert (before.scene, after.scene, after.lettuce_index) == (1, 2, 4)
    assert state.position[2] == pytest.approx(430.0, abs=0.5)
    assert {n.device for n in nodes} == {"arm", "hand", "camera", "sim"}
    assert all(n.error is None for n in nodes)


async def test_a_task_that_swallows_its_cancel_does_not_hang_the_nodes_shutdown(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """A stop under systemd must end: a node task deaf to cancellation (the 3.11 wait_for
    race once made one, cellctl/core/aio.py) is asked twice, named in the log, and left."""
    import drivers.node as node_mod

    monkeypatch.setattr(node_mod, "TASK_STOP_WAIT", 0.1)
    clock = WallClock()
    cam = FakeCamera(clock)
    free = asyncio.Event()

    class DeafCameraNode(CameraNode):
        def declare(self) -> None:
            super().declare()
            self.spawn(self._deaf(), "deaf")

        async def _deaf(self) -> None:
            while not free.is_set():
                with contextlib.suppress(asyncio.CancelledError):
                    await asyncio.sleep(10)

    t0 = asyncio.get_running_loop().time()
    async with running(lambda s: [DeafCameraNode(s, Keys("t"), cam, clock)],
                       expect=["camera"]):
        pass
    assert cam.closed
    assert asyncio.get_running_loop().time() - t0 < 4.0
    out = capsys.readouterr().out
    assert "tasks_would_not_stop" in out and "camera:deaf" in out
    free.set()
