"""The device fault seams do what a faulty device does, under the production code that drives
the device: the sim world on a fake clock, the wrappers of cellctl.faults.seams between it and
the ReFlex bridge, the arm's and the camera's callers."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable
from typing import Any, TypeVar

import numpy as np
import pytest

from cellctl.core import aio
from cellctl.core.clock import FakeClock
from cellctl.core.errors import DeviceError, ProtectiveStop
from cellctl.faults.seams import (
    NEGATIVE_READING,
    DeviceFaults,
    FaultArm,
    FaultCamera,
    FaultHand,
)
from cellctl.settings import LayoutSettings
from cellctl.skills.scene import Scene
from drivers.messages import CloseCommand, MoveCommand
from drivers.reflex.bridge import Bridge
from drivers.sim.backends import SimArm, SimCamera, SimHand
from drivers.sim.world import World
from policies.camera import CameraModel
from policies.features import FeatureError

T = TypeVar("T")


def world() -> World:
    w = World.from_options({"seed": 2}, FakeClock())
    w.new_scene()
    return w


async def drive(clock: FakeClock, aw: Awaitable[T], limit: float = 30.0) -> T:
    """Run ``aw`` while advancing the fake clock in 5 ms steps (at most ``limit`` s)."""
    task = asyncio.ensure_future(aw)
    t = 0.0
    while not task.done() and t < limit:
        await clock.advance(0.005)
        t += 0.005
    return await aio.wait_for(task, 1.0)


async def test_a_nan_sample_ends_the_close_and_the_bridge_carries_on() -> None:
    w = world()
    clock: Any = w.clock
    faults = DeviceFaults(nan_sensor=(0, 3))
    hand = FaultHand(SimHand(w, clock), faults)
    published: list[Any] = []
    bridge = Bridge(hand, clock, on_sample=published.append)
    loop = asyncio.create_task(bridge.run())
    try:
        cmd = CloseCommand(thresholds=np.full(3, 30.0), ceiling=90.0)
        with pytest.raises(DeviceError, match="NaN"):
            await drive(clock, bridge.close_until(cmd), 2.0)
        assert not loop.done(), "the bridge's loop died on a NaN"
        assert not published  # nothing it could not vouch for went out
        faults.nan_sensor = None
        await clock.advance(0.2)
        assert published and np.isfinite(published[-1].pressure).all()
    finally:
        loop.cancel()


async def test_a_negative_finger_and_a_jammed_finger() -> None:
    w = world()
    clock: Any = w.clock
    faults = DeviceFaults(negative_finger=2, jammed_finger=1)
    hand = FaultHand(SimHand(w, clock), faults)
    s = await drive(clock, hand.read())
    assert (s.pressure[2] == NEGATIVE_READING).all() and (s.pressure[:2] > -20).all()
    await hand.set_velocity((1.0, 1.0, 1.0))
    await clock.advance(0.3)
    s = w.hand_sample(clock.now(), 99)  # where the fingers are now, from the world
    assert s.flex[1] == pytest.approx(0.0) and s.flex[0] > 0.1  # finger 2 did not move


async def _arm(**faults: Any) -> tuple[FaultArm, World]:
    w = world()
    return FaultArm(SimArm(w, w.clock), DeviceFaults(**faults)), w


def _cmd(x: float = 550.0, z: float = 300.0) -> MoveCommand:
    from cellctl.core.geometry import top_grasp_rotation

    return MoveCommand(np.array([x, 0.0, z]), top_grasp_rotation(0.0), speed=500.0)


async def test_arm_seams() -> None:
    arm, w = await _arm(position_error=(25.0, 0.0, 0.0))
    st = await drive(w.clock, arm.move(_cmd()))  # type: ignore[arg-type]
    assert st.position[0] == pytest.approx(575.0)  # it says where it is: off target
    arm, w = await _arm(target_offset=(0.0, 0.0, 900.0))
    with pytest.raises(ProtectiveStop, match="workspace"):
        await drive(w.clock, arm.move(_cmd()))  # type: ignore[arg-type]
    assert arm.faults.target_offset is None  # one shot
    arm, w = await _arm(speed_factor=0.1)
    clock: Any = w.clock
    t0 = clock.now()
    await drive(clock, arm.move(_cmd(x=450.0)))
    assert clock.now() - t0 > 5 * abs(450.0 - 350.0) / 500.0  # ten times slower (rotation aside)
    arm, w = await _arm(no_motion=True)
    clock = w.clock
    move = asyncio.ensure_future(arm.move(_cmd()))
    await clock.advance(5.0)
    assert not move.done()
    await arm.stop()
    with pytest.raises(DeviceError, match="stopped"):
        await aio.wait_for(move, 1.0)


async def test_camera_seams_as_the_scene_sees_them() -> None:
    w = world()
    faults = DeviceFaults()
    cam = FaultCamera(SimCamera(w, w.clock), faults, w)
    scene = Scene(LayoutSettings(), CameraModel())
    ref = (await cam.reference()).depth
    assert scene.state((await cam.capture()).depth, ref).state.shape == (12,)
    cases: list[tuple[dict[str, Any], str]] = [
        ({"invalid_depth": True}, "invalid_image"),
        ({"empty_table": True}, "no_object"),
        ({"second_head": 230.0}, "multiple_objects"),
    ]
    for fields, reason in cases:
        for k, v in fields.items():
            setattr(faults, k, v)
        with pytest.raises(FeatureError) as err:
            scene.state((await cam.capture()).depth, ref)
        assert err.value.reason == reason
        for k in fields:
            setattr(faults, k, getattr(DeviceFaults(), k))
    last = await cam.capture()
    faults.replay = True
    assert (await cam.capture()).seq == last.seq
    faults.replay, faults.scale_head = False, 1.7
    big = scene.state((await cam.capture()).depth, ref)
    faults.scale_head = None
    small = scene.state((await cam.capture()).depth, ref)
    assert big.state[4] > 1.5 * small.state[4]  # l_a: the head seen 1.7 times its length
