"""b-CAP codec (against hand-built bytes from the spec), the client, and the Denso arm backend
against the b-CAP stand-in server: start-up sequence, moves, slave mode, every error path."""

from __future__ import annotations

import asyncio
import struct
import time

import numpy as np
import pytest

from cellctl.core.clock import WallClock
from cellctl.core.errors import ConfigError, DeviceError, DeviceTimeout, ProtectiveStop
from cellctl.core.geometry import rotation_from_rpy_deg, top_grasp_rotation
from drivers.base import REGISTRY, BackendContext
from drivers.denso import bcap
from drivers.denso.arm import DensoArm, slave_path
from drivers.denso.bcap import Packet, Variant
from drivers.messages import MoveCommand
from tests.drivers.standins import bcap_server as sv

# ---------------------------------------------------------------- codec


def test_packet_layout_matches_spec_bytes() -> None:
    # service_start("") built by hand: SOH, len, serial 1, reserved 0, id 1, argc 1,
    # arg: datalen 10, vt 8 (BSTR), count 1, bstr len 0 ... EOT
    pkt = bcap.encode_packet(Packet(serial=1, code=1, args=[""]))
    arg = struct.pack("<HII", 8, 1, 0)
    want = struct.pack("<BIHHiH", 1, 16 + 4 + len(arg), 1, 0, 1, 1) + \
        struct.pack("<I", len(arg)) + arg + b"\x04"
    assert pkt == want


def test_bstr_is_utf16le_with_byte_length() -> None:
    enc = bcap.encode_variant("Arm")
    assert enc == struct.pack("<HII", 8, 1, 6) + "Arm".encode("utf-16-le")


def test_variant_array_has_no_per_element_length() -> None:
    enc = bcap.encode_variant([[1.0, 2.0], "P", "@E"])
    want = struct.pack("<HI", 0x2000 | 12, 3) + struct.pack("<HI", 0x2000 | 5, 2) + \
        struct.pack("<dd", 1.0, 2.0) + bcap.encode_variant("P") + bcap.encode_variant("@E")
    assert enc == want


@pytest.mark.parametrize("value", [
    None, True, False, 7, -3, 2.5, "TakeArm", "", b"\x01\x02", [1, 2, 3], [1.5, -2.0],
    ["a", "bc"], [[350.0, 1.0, 2.0], "P", "@E"], Variant(bcap.VT_UI4, 0xFFFFFFF0),
    Variant(bcap.VT_ARRAY | bcap.VT_R4, [1.0, 0.5]), Variant(bcap.VT_I2, -5),
])
def test_variant_roundtrip(value: object) -> None:
    enc = bcap.encode_variant(value)
    dec, off = bcap.decode_variant(enc)
    assert off == len(enc)
    want = value.value if isinstance(value, Variant) else value
    if isinstance(want, tuple):
        want = list(want)
    assert dec == want


def test_packet_roundtrip_and_reply_hresult() -> None:
    p = Packet(serial=0xFFFF, code=-0x7BDFBFAF, args=[Variant(bcap.VT_UI4, 22), "CurPos", None])
    q = bcap.decode_packet(bcap.encode_packet(p))
    assert (q.serial, q.code, q.args) == (0xFFFF, p.code, [22, "CurPos", None])
    assert bcap.failed(q.code) and bcap.hresult_hex(q.code) == "0x84204051"


@pytest.mark.parametrize("mutate, message", [
    (lambda b: b[:10], "shorter"),
    (lambda b: b"\x02" + b[1:], "SOH"),
    (lambda b: b[:-1] + b"\x05", "EOT"),
    (lambda b: b[:1] + struct.pack("<I", len(b) + 3) + b[5:], "length field"),
    (lambda b: b[:13] + struct.pack("<H", 4) + b[15:], "missing"),
    (lambda b: b[:15] + struct.pack("<I", 999) + b[19:], "runs past"),
])
def test_malformed_packets_are_refused(mutate, message: str) -> None:
    good = bcap.encode_packet(Packet(1, 64, [Variant(bcap.VT_UI4, 1), "Motor", [1, 0]]))
    with pytest.raises(bcap.BCapCodecError, match=message):
        bcap.decode_packet(mutate(good))


def test_unencodable_value_is_refused() -> None:
    with pytest.raises(bcap.BCapCodecError):
        bcap.encode_variant(object())


# ---------------------------------------------------------------- arm against the stand-in

HOME_R = rotation_from_rpy_deg(180.0, 0.0, 0.0)


@pytest.fixture
def server():
    # Motor on answers at once here; test_motor_on_blocks_with_keepalives and the contract
    # suite hold the client to a Motor that blocks
    srv = sv.BcapStandin(motor_on_time=0.0)
    srv.start()
    yield srv
    srv.stop()


def make_arm(server: sv.BcapStandin, **opts: object) -> DensoArm:
    options = {"host": "127.0.0.1", "port": server.port, "call_timeout": 0.5,
               "connect_timeout": 1.0, "poll_period": 0.005, "move_timeout": 5.0, **opts}
    arm = REGISTRY.create("arm", "bcap", options, BackendContext(clock=WallClock()))
    assert isinstance(arm, DensoArm)
    return arm


@pytest.fixture
async def arm(server):
    a = make_arm(server)
    await a.start()
    yield a
    await a.close()


def cmd(x: float, y: float, z: float, speed: float = 250.0, linear: bool = True,
        angle: float = 0.0) -> MoveCommand:
    return MoveCommand(position=np.array([x, y, z]), rotation=top_grasp_rotation(angle),
                       speed=speed, linear=linear)


async def test_start_follows_densos_sequence(server, arm) -> None:
    names = server.names()
    assert names[:7] == ["service_start", "controller_connect", "controller_getrobot",
                         "TakeArm", "Motor", "ExtSpeed", "CurPos"]
    assert server.motor
    # keep-alives asked for as denso_robot_ros bcap_service does; TakeArm with Keep=1
    assert server.args_of("service_start")[0] == [",WDT=400,InvokeTimeout=180000"]
    assert server.wdt_ms == 400
    assert server.args_of("TakeArm")[0][2] == [0, 1] and server.tool == 1
    np.testing.assert_allclose(arm.state().position, sv.HOME[:3], atol=1e-6)


async def test_takearm_keeps_the_gripper_tool(server, arm) -> None:
    # Keep=0 would reset the tool to the flange: the gripper would end up 150 mm off
    await arm.move(cmd(550.0, 0.0, 200.0))
    np.testing.assert_allclose(server.pose(tool=1)[:3], [550, 0, 200], atol=1e-6)
    np.testing.assert_allclose(arm.state().position, [550, 0, 200], atol=1e-6)


async def test_configured_tool_is_selected(server) -> None:
    srv = sv.BcapStandin(motor_on_time=0.0, pendant_tool=0)
    srv.start()
    try:
        arm = make_arm(srv, tool=1)
        await arm.start()
        assert srv.args_of("robot_change")[0][1] == "Tool1" and srv.tool == 1
        await arm.move(cmd(500.0, 0.0, 250.0))
        np.testing.assert_allclose(srv.pose(tool=1)[:3], [500, 0, 250], atol=1e-6)
        await arm.close()
    finally:
        srv.stop()


@pytest.mark.parametrize("opts, ok", [
    # (client options, start succeeds) against a Motor on that blocks 1.2 s
    ({}, True),  # keep-alives every 400 ms, per-receive timeout 3 s
    # silence never reaches 0.6 s (6 keep-alive periods: a loaded 2-core host once starved
    # the loop past 0.3 s), though the Motor call takes twice that
    ({"watchdog_ms": 100, "recv_timeout": 0.6}, True),
    ({"motor_timeout": 0.8}, False),  # the whole Motor call has its own deadline
])
async def test_motor_on_blocks_with_keepalives(opts, ok) -> None:
    srv = sv.BcapStandin(motor_on_time=1.2)
    srv.start()
    try:
        arm = make_arm(srv, **opts)  # call_timeout 0.5: far less than Motor takes
        if ok:
            await arm.start()
            assert srv.motor and arm.client.keepalives >= 2 and srv.keepalives_sent >= 2
            await arm.move(cmd(500.0, 0.0, 300.0))
        else:
            with pytest.raises(DeviceTimeout, match="still executing") as ei:
                await arm.start()
            assert "Motor" in ei.value.function
        await arm.close()
    finally:
        srv.stop()


async def test_silent_controller_times_out_per_receive() -> None:
    srv = sv.BcapStandin(motor_on_time=1.2)
    srv.start()
    try:
        # a controller that goes silent mid-call: the silence ends the wait, long before any
        # whole-call deadline
        arm = make_arm(srv, recv_timeout=0.3, watchdog_ms=80, call_timeout=30.0)
        srv.inject("stall", function="ExtSpeed")
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout, match="sent nothing"):
            await arm.start()
        assert time.monotonic() - t0 < 3.0
        await arm.close()
    finally:
        srv.stop()


async def test_motion_complete_waits_for_the_motion(server, arm) -> None:
    server.settle_time = 1.0  # (scaled) the command is done long before the arm stops
    state = await arm.move(cmd(550.0, 0.0, 150.0, speed=200.0))
    np.testing.assert_allclose(state.position, [550, 0, 150], atol=1e-6)
    assert all(a[2] == [-1, 1] for a in server.args_of("MotionComplete"))


async def test_not_a_bcap_port_fails_fast() -> None:
    async def silent(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await reader.read()  # accepts TCP, never answers b-CAP

    srv = await asyncio.start_server(silent, "127.0.0.1", 0)
    port = srv.sockets[0].getsockname()[1]
    arm = REGISTRY.create("arm", "bcap", {"host": "127.0.0.1", "port": port,
                                          "recv_timeout": 0.5},
                          BackendContext(clock=WallClock()))
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout) as ei:
        await arm.start()
    assert ei.value.reason == "not b-CAP" and "b-CAP port" in ei.value.message
    assert time.monotonic() - t0 < 2.0
    await arm.close()
    srv.close()


async def test_move_arrives_and_sends_p_type_pose(server, arm) -> None:
    state = await arm.move(cmd(550.0, 0.0, 200.0, angle=0.3))
    np.testing.assert_allclose(state.position, [550, 0, 200], atol=1e-6)
    np.testing.assert_allclose(server.pose()[:3], [550, 0, 200], atol=1e-6)
    move = next(a for n, a in server.calls if n == "robot_move")
    assert move[1] == 2  # MOVE L for linear
    values, kind, passing = move[2]
    assert (kind, passing, len(values)) == ("P", "@E", 7)
    np.testing.assert_allclose(rotation_from_rpy_deg(*values[3:6]), top_grasp_rotation(0.3),
                               atol=1e-9)
    assert "NEXT" in move[3] and "SPEED=25.0" in move[3]  # 250 mm/s of 1000 → 25 %


async def test_point_to_point_and_speed_cap(server, arm) -> None:
    await arm.move(cmd(500.0, 0.0, 300.0, speed=5000.0, linear=False))
    move = next(a for n, a in server.calls if n == "robot_move")
    assert move[1] == 1 and "SPEED=50.0" in move[3]  # capped at speed_limit


async def test_stop_during_move_halts_it(server, arm) -> None:
    task = asyncio.create_task(arm.move(cmd(550.0, 100.0, 50.0, speed=10.0)))
    await asyncio.sleep(0.1)
    await arm.stop()
    with pytest.raises(DeviceError) as ei:
        await task
    assert ei.value.reason == "stopped"
    assert "robot_halt" in server.names()
    p1 = server.pose()
    await asyncio.sleep(0.05)
    assert server.pose() == p1  # halted, not still moving
    assert p1[2] > 60.0


async def test_motstop_mode(server) -> None:
    arm = make_arm(server, stop_mode="motstop")
    await arm.start()
    task = asyncio.create_task(arm.move(cmd(550.0, 100.0, 50.0, speed=10.0)))
    await asyncio.sleep(0.05)
    await arm.stop()
    with pytest.raises(DeviceError):
        await task
    assert "Motstop" in server.names()
    await arm.close()


@pytest.mark.parametrize("fault, expected, reason_or_code", [
    # (injected fault, exception, HRESULT code or reason attribute)
    (dict(kind="error", function="robot_move", code=sv.E_FAIL), DeviceError, "0x80004005"),
    # public codes: the arm stopped itself, by the list
    (dict(kind="error", function="robot_move", code=sv.E_J1_SPEED_OVER), ProtectiveStop,
     "0x84204051"),
    (dict(kind="error", function="MotionComplete", code=sv.E_SLAVE_UNDERRUN), ProtectiveStop,
     "0x84201482"),
    # a code no list knows: the controller holds an error, so the arm stopped itself
    (dict(kind="protective_during_move", function="robot_move", after=0.5), ProtectiveStop,
     "0x8440F002"),
    # the same unknown code while the controller holds no error: a failed call, not a stop
    (dict(kind="error", function="robot_move", code=sv.E_PROTECTIVE), DeviceError,
     "0x8440F002"),
    (dict(kind="drop", function="robot_move"), DeviceError, "connection lost"),
    (dict(kind="drop", function="CurPos"), DeviceError, "connection lost"),
    (dict(kind="stall", function="MotionComplete"), DeviceTimeout, "timeout"),
    (dict(kind="malformed", function="robot_move"), DeviceError, "connection lost"),
])
async def test_move_fault_table(server, arm, fault, expected, reason_or_code) -> None:
    server.inject(**fault)
    with pytest.raises(expected) as ei:
        await arm.move(cmd(550.0, 0.0, 100.0))
    err = ei.value
    assert type(err) is expected
    got = err.context.get("code", err.context.get("reason"))
    assert got == reason_or_code
    assert "function" in err.context
    assert "reset" in err.message or "start the arm" in err.message
    if err.context.get("code") == "0x8440F002":  # described by the controller itself
        assert "Safety input opened" in err.message


async def test_workspace_limit_is_protective_stop_and_reset_clears(server, arm) -> None:
    with pytest.raises(ProtectiveStop) as ei:
        await arm.move(cmd(550.0, 0.0, -50.0))
    assert ei.value.code == "0x8420F001" and "Out of motion range" in ei.value.message
    assert arm.state().fault.startswith("protective_stop")
    with pytest.raises(ProtectiveStop):  # refused locally until reset
        await arm.move(cmd(550.0, 0.0, 100.0))
    await arm.reset()
    assert arm.state().fault == "" and server.error == 0 and server.motor
    assert "ClearError" in server.names()
    state = await arm.move(cmd(550.0, 0.0, 100.0))
    np.testing.assert_allclose(state.position, [550, 0, 100], atol=1e-6)


async def test_dropped_connection_then_start_reconnects(server, arm) -> None:
    server.drop_all()
    await asyncio.sleep(0.05)
    with pytest.raises(DeviceError) as ei:
        await arm.move(cmd(500.0, 0.0, 300.0))
    assert ei.value.reason in ("connection lost", "not connected")
    with pytest.raises(DeviceError, match="not connected"):
        await arm.move(cmd(500.0, 0.0, 300.0))
    await arm.start()
    assert server.connections == 2
    await arm.move(cmd(500.0, 0.0, 300.0))


async def test_unreachable_controller() -> None:
    from cellctl.core.bus import free_port

    arm = REGISTRY.create("arm", "bcap", {"host": "127.0.0.1", "port": free_port(),
                                          "connect_timeout": 0.5},
                          BackendContext(clock=WallClock()))
    with pytest.raises(DeviceError, match="cannot reach"):
        await arm.start()


@pytest.mark.parametrize("function, code, expected", [
    ("TakeArm", sv.E_FAIL, DeviceError),
    ("Motor", sv.E_SLAVE_UNDERRUN, ProtectiveStop),
    ("controller_connect", sv.E_HANDLE, DeviceError),
])
async def test_start_fault_table(server, function, code, expected) -> None:
    server.inject("error", function=function, code=code)
    arm = make_arm(server)
    with pytest.raises(expected) as ei:
        await arm.start()
    assert function in ei.value.function
    await arm.close()


async def test_close_releases_everything(server, arm) -> None:
    await arm.close()
    tail = server.names()[-6:]
    assert tail == ["Motor", "GiveArm", "robot_release", "controller_disconnect",
                    "service_stop"][-len(tail):] or tail[-5:] == [
        "Motor", "GiveArm", "robot_release", "controller_disconnect", "service_stop"]
    assert not arm.client.connected


# ---------------------------------------------------------------- slave mode


def test_slave_path_is_straight_paced_and_ends_on_target() -> None:
    r = top_grasp_rotation(0.0)
    pts = slave_path(np.array([0.0, 0, 0]), r, np.array([10.0, 0, 0]), r, speed=100.0,
                     period=0.008)
    assert len(pts) == 13  # 10 mm at 0.8 mm per 8 ms → ceil(12.5)
    steps = np.diff(np.array([[0, 0, 0]] + [p[:3] for p in pts]), axis=0)
    assert np.all(np.linalg.norm(steps, axis=1) <= 0.8 + 1e-9)
    assert np.allclose(steps[:, 1:], 0)
    assert pts[-1][:3] == [10.0, 0.0, 0.0]


async def test_slave_mode_feeds_every_8ms(server) -> None:
    arm = make_arm(server, slave_mode=True)
    await arm.start()
    await arm.move(cmd(350.0, 100.0, 410.0, speed=200.0))  # 40 mm at 1.6 mm per 8 ms: 25
    names = server.names()
    i = names.index("slvChangeMode")
    assert server.calls[i][1][2] == 0x101
    # formats set first (denso_robot_core ChangeMode): the slvMove reply is a P-type pose
    assert names[i - 2:i] == ["slvSendFormat", "slvRecvFormat"]
    assert server.calls[i - 1][1][2] == 0x0001
    assert names.count("slvMove") == server.slave_moves == 25
    assert "slave underrun" not in server.events
    assert server.calls[len(names) - 1 - names[::-1].index("slvChangeMode")][1][2] == 0
    np.testing.assert_allclose(arm.state().position, [350, 100, 410], atol=1e-6)
    assert arm.slave_stats.commands == 25
    await arm.close()


async def test_slave_mode_missed_period_faults(server) -> None:
    arm = make_arm(server, slave_mode=True)
    await arm.start()
    loop = asyncio.get_running_loop()
    # The host stalls for 300 ms mid-motion (the RC8 would see an empty buffer).
    loop.call_later(0.1, time.sleep, 0.3)
    with pytest.raises(ProtectiveStop) as ei:
        await arm.move(cmd(350.0, 100.0, 370.0, speed=100.0))
    assert ei.value.code == "0x84201482" and "8 ms" in ei.value.message
    assert "slave underrun" in server.events
    assert arm.slave_stats.late >= 1
    await arm.reset()
    await arm.move(cmd(350.0, 100.0, 400.0, speed=500.0))
    await arm.close()


async def test_stop_during_slave_move(server) -> None:
    arm = make_arm(server, slave_mode=True)
    await arm.start()
    task = asyncio.create_task(arm.move(cmd(350.0, 100.0, 200.0, speed=100.0)))
    await asyncio.sleep(0.1)
    await arm.stop()
    with pytest.raises(DeviceError) as ei:
        await task
    assert ei.value.reason == "stopped"
    await asyncio.sleep(0.1)
    assert "slave underrun" not in server.events  # left slave mode instead of starving it
    # the state is the last slvMove reply read as a pose: on the path, where the arm halted
    st = arm.state().position
    assert abs(st[0] - 350.0) < 1e-6 and abs(st[1] - 100.0) < 1e-6 and 200.0 <= st[2] <= 450.0
    np.testing.assert_allclose(st, server.pose()[:3], atol=2.0)
    await arm.close()


# ---------------------------------------------------------------- config


@pytest.mark.parametrize("options, field", [
    ({"port": 0}, "arm.port"),
    ({"call_timeout": -1}, "arm.call_timeout"),
    ({"speed_limit": 150}, "arm.speed_limit"),
    ({"stop_mode": "brake"}, "arm.stop_mode"),
    ({"slave_period": 0.5}, "arm.slave_period"),
    ({"slave_mode_value": 0x102}, "arm.slave_mode_value"),
    ({"bogus": 1}, "arm.bogus"),
    ({"watchdog_ms": 50}, "arm.watchdog_ms"),
    ({"watchdog_ms": 4000}, "arm.recv_timeout"),
    ({"tool": 99}, "arm.tool"),
    ({"motor_timeout": 0}, "arm.motor_timeout"),
])
def test_config_errors_name_the_field(options, field) -> None:
    with pytest.raises(ConfigError) as ei:
        REGISTRY.create("arm", "bcap", options, BackendContext(clock=WallClock()))
    assert ei.value.field == field


async def test_slave_buffer_full_resends_the_same_pose(server) -> None:
    arm = make_arm(server, slave_mode=True)
    await arm.start()
    server.inject("error", function="slvMove", code=0x83201483 - (1 << 32))  # E_BUF_FULL
    await arm.move(cmd(350.0, 100.0, 410.0, speed=200.0))
    assert server.slave_moves == 25  # every pose accepted once
    assert server.names().count("slvMove") == 26 and arm.slave_stats.commands == 26
    np.testing.assert_allclose(arm.state().position, [350, 100, 410], atol=1e-6)
    await arm.close()


def test_standin_sends_no_garbage_unless_asked() -> None:
    import socket

    for every, want in ((0, 0), (3, 2)):
        with sv.running(noise_every=every) as srv, socket.create_connection(
                ("127.0.0.1", srv.port), 2) as sock:
            sock.settimeout(2)
            noisy = 0
            for k in range(1, 7):
                sock.sendall(bcap.encode_packet(Packet(k, bcap.ID_SERVICE_START, [""])))
                first = sock.recv(1)
                if first != b"\x01":
                    noisy += 1
                    sock.recv(1)  # the second garbage byte
                    assert sock.recv(1) == b"\x01"
                (length,) = struct.unpack("<I", sock.recv(4))
                rest = b""
                while len(rest) < length - 5:
                    rest += sock.recv(length - 5 - len(rest))
            assert noisy == want


async def test_client_resyncs_on_opt_in_garbage() -> None:
    with sv.running(motor_on_time=0.0, noise_every=2) as srv:
        arm = make_arm(srv)
        await arm.start()
        await arm.move(cmd(500.0, 0.0, 300.0))
        await arm.close()
