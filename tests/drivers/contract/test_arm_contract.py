"""The Arm contract, one suite for every backend: sim (shared world) and bcap (b-CAP stand-in)."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from cellctl.core import aio
from cellctl.core.errors import DeviceError, ProtectiveStop
from cellctl.core.geometry import rotation_angle_between, top_grasp_rotation
from drivers.messages import ArmState, MoveCommand
from tests.drivers.contract import backends

BACKENDS = ["sim", "bcap"]
TOL_MM, TOL_DEG = 1.0, 0.5


def move(x: float, y: float, z: float, angle: float = 0.0, speed: float = 800.0) -> MoveCommand:
    return MoveCommand(position=np.array([x, y, z]), rotation=top_grasp_rotation(angle),
                       speed=speed, linear=True)


def close_to(s: ArmState, c: MoveCommand) -> bool:
    return (float(np.linalg.norm(s.position - c.position)) <= TOL_MM
            and math.degrees(rotation_angle_between(s.rotation, c.rotation)) <= TOL_DEG)


@pytest.mark.parametrize("backend", BACKENDS)
async def test_move_arrives_and_state_reports_it(backend: str) -> None:
    async with backends.arm(backend) as h:
        for c in (move(550.0, 0.0, 250.0, 0.4), move(450.0, -100.0, 300.0, -0.6)):
            got = await aio.wait_for(h.device.move(c), 20)
            assert isinstance(got, ArmState) and close_to(got, c)
            s = h.device.state()
            s.validate()
            assert close_to(s, c) and not s.moving and s.fault == ""


@pytest.mark.parametrize("backend", BACKENDS)
async def test_stop_during_a_move_halts_it(backend: str) -> None:
    async with backends.arm(backend) as h:
        target = move(550.0, 100.0, 200.0, speed=20.0)  # ~10 s of travel
        task = asyncio.create_task(h.device.move(target))
        await h.clock.sleep(0.5)  # device time: the arm is well under way, far from the target
        await h.device.stop()
        with pytest.raises(DeviceError) as ei:
            await aio.wait_for(task, 5)
        assert not isinstance(ei.value, ProtectiveStop)
        a = h.device.state()
        await h.clock.sleep(0.5)
        b = h.device.state()
        assert not close_to(b, target)
        assert float(np.linalg.norm(b.position - a.position)) < 1.0  # it stays where it halted
        assert not b.moving


@pytest.mark.parametrize("backend", BACKENDS)
async def test_limit_is_a_protective_stop_that_reset_clears(backend: str) -> None:
    async with backends.arm(backend) as h:
        with pytest.raises(ProtectiveStop) as ei:
            await aio.wait_for(h.device.move(move(550.0, 0.0, -50.0)), 20)  # below the table
        assert ei.value.message
        assert h.device.state().fault != ""
        await h.device.reset()
        assert h.device.state().fault == ""
        c = move(500.0, 0.0, 300.0)
        assert close_to(await aio.wait_for(h.device.move(c), 20), c)
