"""The scene skill (``cellctl.skills.scene``): one state for a head, whoever looks at it.

The identical-state test puts a head across the pick area's edge in the sim world and takes its
12-dim state through the three paths that turn a frame into a state — the supervisor's predict,
``cellctl teach``'s demonstration start, the direct demonstrations — each in its own world built
from the same seed (so the same frame), and checks they agree to the bit, and that it is the
whole head's state, not the one cut at the edge.
"""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pytest

from cellctl.core.clock import FakeClock
from cellctl.core.geometry import top_grasp_rotation
from cellctl.core.keys import Keys
from cellctl.settings import LayoutSettings, Settings
from cellctl.skills.scene import Scene
from cellctl.supervisor import Supervisor
from cellctl.teach import TeachSession, TeachSettings
from cellctl.teach.direct import direct_demos
from drivers.messages import DepthFrame, TeleopInput
from drivers.sim.lettuce import LettucePose
from drivers.sim.teacher import SimTeacher
from drivers.sim.world import World
from policies import features
from policies.dataset import DemoWriter
from tests.cellctl.supervisor_fakes import Rig


def scene_world() -> World:
    world = World.from_options({"seed": 0}, FakeClock())
    world.use_batch("test")
    return world


# the longest head of the unseen batch (chosen by its length, not by its place in the batch,
# which moves whenever the sim draws one more property per head), lying across the pick area's
# far edge (y_min = -250 mm) and seen obliquely: cut at the edge it loses a good part of its
# length
HEAD = max(scene_world().batch, key=lambda head: head.length).index
POSE = LettucePose(650.0, -200.0, 1.3, 0.0)


def place(world: World) -> Any:
    return world.new_scene(HEAD, t=0.0, pose=POSE)


class WorldCamera:
    """The sim world's camera as a device port (what a camera node serves)."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.frames: list[DepthFrame] = []

    async def capture(self, color: bool = True, timeout: float | None = None) -> DepthFrame:
        frame = self.world.capture(color=color)
        self.frames.append(frame)
        return frame

    async def reference(self, timeout: float | None = None) -> DepthFrame:
        return self.world.reference()


async def supervisor_state() -> tuple[np.ndarray, DepthFrame]:
    world = scene_world()
    place(world)
    rig = Rig()
    camera = WorldCamera(world)
    kw = {**rig.kwargs(), "camera": camera, "camera_model": world.camera}
    kw.pop("features")  # the real policies.features
    async with Supervisor(rig.config, None, rig.policy, clock=FakeClock(), **kw) as sup:
        rig.presence.all()
        await asyncio.sleep(0.01)
        await sup.start(cycles=1)
        assert await sup.wait_resting(20) in ("idle", "fault")
        assert sup.cycle is not None and sup.cycle.state is not None, sup.last_fault
        return np.asarray(sup.cycle.state), camera.frames[0]


async def teach_state(tmp_path: Any) -> tuple[np.ndarray, DepthFrame]:
    world = scene_world()
    place(world)
    rig = Rig()
    camera = WorldCamera(world)
    with DemoWriter(tmp_path / "demos.csv") as writer:
        ts = TeachSession(None, Keys("t1"), writer, settings=Settings(), teach=TeachSettings(),
                          arm=rig.arm, hand=rig.hand, camera=camera,
                          camera_model=world.camera)
        await ts.handle(TeleopInput(stamp=0.0, seq=1, position=np.array([500.0, 0.0, 300.0]),
                                    rotation=top_grasp_rotation(0.0)))
        assert ts.phase == "following"
        d = ts._demo
        assert d is not None and d.state is not None, d and d.state_error
        return np.asarray(d.state), camera.frames[0]


async def test_one_state_for_a_head_across_the_pick_area_edge(tmp_path: Any) -> None:
    running, run_frame = await supervisor_state()
    teaching, teach_frame = await teach_state(tmp_path)
    gen = direct_demos(scene_world(), SimTeacher(seed=1, inconsistent_share=0.0), 1,
                       batch="test", place=place)
    assert len(gen.demos) == 1 and not gen.skipped
    direct = gen.demos.states[0]
    # the same scene, the same frame: the paths differ only in how they look at it
    np.testing.assert_array_equal(run_frame.depth, teach_frame.depth)
    assert running.shape == (12,)
    np.testing.assert_array_equal(running, teaching)
    np.testing.assert_array_equal(running, direct)
    # ... and it is the whole head, not the head cut at the pick area's edge
    ref = scene_world().reference().depth
    scene = Scene(LayoutSettings(), scene_world().camera)
    whole = features.extract_state(run_frame.depth, ref, scene.camera).state
    cut = features.extract_state(np.where(scene.pick_mask, run_frame.depth, ref), ref,
                                 scene.camera).state
    np.testing.assert_allclose(running, whole)
    assert whole[4] - cut[4] > 30.0  # the edge cuts this head short (length l_a, mm)


def test_pick_depth_keeps_whole_heads_and_drops_the_placed_one() -> None:
    """A head reaching past the pick area's edge is kept whole (cutting it shortened the state
    by up to 140 mm); a head lying at the place point is replaced by the reference."""
    world = scene_world()
    ref = world.reference().depth
    scene = Scene(LayoutSettings(), world.camera)
    place(world)
    depth = world.capture(t=0.0, color=False).depth
    whole = features.extract_state(depth, ref, world.camera).state
    kept = features.extract_state(scene.pick_depth(depth, ref), ref, world.camera).state
    assert np.allclose(kept, whole)
    np.testing.assert_array_equal(scene.state(depth, ref).state, kept)
    cut = features.extract_state(np.where(scene.pick_mask, depth, ref), ref,
                                 world.camera).state
    assert whole[4] - cut[4] > 30.0  # the edge cut this head short (length, mm)
    # the same head lying at the place point is not in the pick area at all
    world.new_scene(HEAD, t=0.0, pose=LettucePose(550.0, 480.0, 0.0, 0.0))
    depth = world.capture(t=0.0, color=False).depth
    with pytest.raises(features.FeatureError) as err:
        scene.state(depth, ref)
    assert err.value.reason == "no_object"
    # ... but verify finds it at the place point, and not where the lettuce was picked
    assert scene.presence(depth, ref, (650.0, -200.0)) == (False, True)


@pytest.mark.parametrize(("where", "pose", "expected"), [
    # (where the lettuce was, where a head lies now or None, (in pick, at place))
    ((650.0, -200.0), LettucePose(650.0, -200.0, 1.3, 0.0), (True, False)),
    ((500.0, 50.0), LettucePose(650.0, -200.0, 1.3, 0.0), (False, False)),  # another one
    ((500.0, 50.0), LettucePose(550.0, 480.0, 0.3, 0.0), (False, True)),
    ((500.0, 50.0), None, (False, False)),  # the table is empty
])
def test_presence_near_where_the_lettuce_was_and_at_the_place_point(
        where: tuple[float, float], pose: LettucePose | None,
        expected: tuple[bool, bool]) -> None:
    world = scene_world()
    ref = world.reference().depth
    if pose is None:
        world.clear_scene()
    else:
        world.new_scene(HEAD, t=0.0, pose=pose)
    depth = world.capture(t=0.0, color=False).depth
    assert Scene(LayoutSettings(), world.camera).presence(depth, ref, where) == expected
