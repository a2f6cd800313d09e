"""Fakes of the supervisor's collaborators (device clients, features, policy, presence) sharing
one tiny world, so what the camera sees follows what the hand did."""

from __future__ import annotations

import asyncio
import dataclasses
import time
from typing import Any

import cv2
import numpy as np

from cellctl.core.config import Config
from cellctl.core.errors import DeviceError
from cellctl.core.geometry import top_grasp_rotation
from cellctl.settings import Settings
from drivers.messages import ArmState, CloseResult, DepthFrame
from policies import features
from policies.camera import CameraModel

H, W = 424, 512
TABLE_MM = 1100


class World:
    """One lettuce: on the table at ``pos``, in the hand, or at the place point."""

    def __init__(self, pos: tuple[float, float] = (550.0, -50.0)) -> None:
        self.pos = np.array(pos, float)
        self.where = "pick"  # pick | held | place (last one placed, no new one)
        self.placed = 0
        self.respawn = True  # a new lettuce arrives in the pick area after each place
        self.cam = CameraModel()
        v, u = np.mgrid[0:H, 0:W].astype(float)
        p = self.cam.pixel_to_base(u, v, np.full_like(u, TABLE_MM))
        self.x, self.y = p[..., 0], p[..., 1]
        self.seq = 0

    def depth(self) -> np.ndarray:
        d = np.full((H, W), TABLE_MM, np.uint16)
        centres = [np.array([550.0, 480.0])] if self.placed else []
        if self.where == "pick":
            centres.append(self.pos)
        for c in centres:
            inside = (self.x - c[0]) ** 2 / 80.0 ** 2 + (self.y - c[1]) ** 2 / 55.0 ** 2 <= 1
            d[inside] = TABLE_MM - 80
        return d

    def put_down(self, at_place: bool) -> None:
        if not at_place:
            self.where = "pick"
            return
        self.placed += 1
        self.where = "pick" if self.respawn else "place"
        if self.respawn:
            # far (> pick_radius) from the previous spot, so verify can tell them apart
            self.pos = np.array([450.0, -170.0] if self.placed % 2 else [640.0, 70.0])


_JPEG = np.frombuffer(cv2.imencode(".jpg", np.full((24, 32, 3), 90, np.uint8))[1].tobytes(),
                      np.uint8)


def frame(world: World, reference: bool = False, color: bool = True) -> DepthFrame:
    world.seq += 1
    d = np.full((H, W), TABLE_MM, np.uint16) if reference else world.depth()
    jpeg = _JPEG.copy() if color and not reference else np.zeros(0, np.uint8)
    return DepthFrame(stamp=float(world.seq), seq=world.seq, depth=d, reference=reference,
                      color_jpeg=jpeg, color_width=32 if jpeg.size else 0,
                      color_height=24 if jpeg.size else 0)


class Gate:
    """Makes the n-th call of a verb hang until released (or forever)."""

    def __init__(self) -> None:
        self.hang: dict[str, int] = {}
        self.calls: dict[str, int] = {}
        self.entered = asyncio.Event()
        self.release = asyncio.Event()
        self.errors: dict[str, tuple[int, Exception]] = {}
        self.latency = 0.0  # s of wall time every device call takes (benchmarks)
        self.total_calls = 0

    async def check(self, verb: str) -> None:
        self.total_calls += 1
        if self.latency:
            await asyncio.sleep(self.latency)
        n = self.calls.get(verb, 0)
        self.calls[verb] = n + 1
        if verb in self.errors and self.errors[verb][0] == n:
            raise self.errors[verb][1]
        if self.hang.get(verb) == n:
            self.entered.set()
            await self.release.wait()


class FakeArm:
    def __init__(self, world: World, gate: Gate) -> None:
        self.world, self.gate = world, gate
        self.moves: list[Any] = []
        self.stops = 0
        self.resets = 0
        self.position = np.array([350.0, 100.0, 450.0])

    async def move(self, cmd: Any, timeout: float | None = None) -> ArmState:
        await self.gate.check("move")
        self.moves.append(cmd)
        self.position = np.asarray(cmd.position, float)
        return ArmState(stamp=0.0, position=self.position.copy(),
                        rotation=np.asarray(cmd.rotation, float))

    async def stop(self) -> None:
        self.stops += 1

    async def reset(self) -> None:
        await self.gate.check("reset")
        self.resets += 1


def _result(reason: str, spt: Any) -> CloseResult:
    z3 = np.zeros(3)
    return CloseResult(reason=reason, finger=0 if reason == "threshold" else -1, stamp=0.0,
                       seq=0, pressure=np.zeros((3, 9), np.float32),
                       spt=np.asarray(spt, float), flex=np.zeros(3, np.float32),
                       overshoot=z3, peak_after_stop=z3)


class FakeInbox:
    """What ``cellctl.core.bus.Inbox`` offers a reader: ``get`` and ``undeclare``."""

    def __init__(self, queue: asyncio.Queue[Any] | None = None) -> None:
        self.queue: asyncio.Queue[Any] = queue if queue is not None else asyncio.Queue()
        self.undeclared = False

    async def get(self) -> Any:
        return await self.queue.get()

    def undeclare(self) -> None:
        self.undeclared = True


@dataclasses.dataclass
class Tactile:
    stamp: float
    seq: int
    pressure: Any
    flex: Any
    preshape: float = 0.0
    closing: bool = False
    contact: Any = None


class FakeHand:
    """close_until: "threshold" by default; ``edge_ignores`` publishes closing samples past the
    threshold and never returns by itself (a broken edge)."""

    def __init__(self, world: World, gate: Gate, arm: FakeArm) -> None:
        self.world, self.gate, self.arm = world, gate, arm
        self.queue: asyncio.Queue[Any] = asyncio.Queue()
        self.stops = 0
        self.opens = 0
        self.closes: list[Any] = []
        self.preshapes: list[tuple[float, float | None]] = []
        self.eases: list[list[float]] = []
        self.close_reason = "threshold"
        self.edge_ignores = False
        self.stopped = asyncio.Event()
        self.seq = 0

    def tactile(self, maxsize: int = 512) -> FakeInbox:
        return FakeInbox(self.queue)

    @staticmethod
    def decode(sample: Any) -> Any:
        return sample

    def publish(self, level: float, closing: bool) -> None:
        self.seq += 1
        p = np.zeros((3, 9), np.float32)
        p[:, :3] = level
        self.queue.put_nowait(Tactile(float(self.seq), self.seq, p, np.zeros(3, np.float32),
                                      closing=closing))

    async def close_until(self, cmd: Any, timeout: float | None = None) -> CloseResult:
        await self.gate.check("close")
        self.closes.append(cmd)
        if self.edge_ignores:
            level = 0.0
            while not self.stopped.is_set():
                level += 10.0
                self.publish(min(level, 127.0), closing=True)
                await asyncio.sleep(0.005)
            return _result("stopped", [level] * 3)
        thr = np.asarray(cmd.thresholds)
        self.publish(float(thr.min()) - 2, closing=True)
        self.publish(float(thr.min()) + 1, closing=False)  # the edge stops in this sample
        if self.close_reason in ("threshold", "ceiling") and np.linalg.norm(
                self.arm.position[:2] - self.world.pos) < 40:
            self.world.where = "held"
        return _result(self.close_reason, thr)

    async def open(self) -> None:
        await self.gate.check("open")
        self.opens += 1
        if self.world.where == "held":
            near_place = np.linalg.norm(self.arm.position[:2] - [550.0, 480.0]) < 50
            self.world.put_down(bool(near_place))

    async def preshape(self, angle: float, flex: float | None = None) -> None:
        self.preshapes.append((angle, flex))
        await self.gate.check("preshape")

    async def stop(self) -> None:
        self.stops += 1
        self.stopped.set()

    async def ease(self, by: Any) -> None:
        await self.gate.check("ease")
        self.eases.append([float(v) for v in by])


class FakeCamera:
    def __init__(self, world: World, gate: Gate) -> None:
        self.world, self.gate = world, gate

    async def capture(self, color: bool = True, timeout: float | None = None) -> DepthFrame:
        await self.gate.check("capture")
        return frame(self.world, color=color)

    async def reference(self, timeout: float | None = None) -> DepthFrame:
        await self.gate.check("reference")
        return frame(self.world, reference=True)


class FakeFeatures:
    """State from the depth image: centroid of the raised pixels (the real module is tested by
    its owners); height = reference - depth; blobs by the real rule."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.calls = 0

    def height_image(self, depth: Any, reference: Any, camera: Any) -> Any:
        return reference.astype(float) - depth.astype(float)

    def extract_state(self, depth: Any, reference: Any, camera: Any) -> Any:
        self.calls += 1
        h = self.height_image(depth, reference, camera)
        m = h > 12
        if m.sum() < 100:
            raise features.FeatureError("no object", reason="no_object")
        x, y = float(self.world.x[m].mean()), float(self.world.y[m].mean())
        state = np.array([x, y, 80.0, 80.0, 160.0, 110.0, 1.0, 0.0, 70.0, 60.0, 75.0, 90.0])
        return type("F", (), {"state": state})()

    @staticmethod
    def find_blobs(height: Any) -> list[Any]:
        return features.find_blobs(height)


@dataclasses.dataclass
class Action:
    position: Any
    rotation: Any
    f: float
    pre: float
    spt: Any
    vector: Any


class FakePolicy:
    checksum = "fake-0001"

    def __init__(self) -> None:
        self.score = 0.5
        self.block_s = 0.0

    def state_score(self, state: Any) -> float:
        return self.score

    def act(self, state: Any, ceiling: float) -> Action:
        if self.block_s:
            time.sleep(self.block_s)
        r = top_grasp_rotation(float(np.arctan2(state[7], state[6])) + np.pi / 2)
        p = np.array([state[0], state[1], 40.0])
        spt = np.array([25.0, 25.0, 30.0])
        vec = np.concatenate([p, r[:, 2], r[:, 0], r[:, 1], [0.3, 0.2], spt])
        return Action(p, r, 0.3, 0.2, spt, vec)


class FakePresence:
    def __init__(self, cell: str = "c1") -> None:
        self.queue: asyncio.Queue[tuple[str, bool]] = asyncio.Queue()
        self.cell = cell

    def set(self, device: str, alive: bool) -> None:
        self.queue.put_nowait((f"cell/{self.cell}/{device}/alive", alive))

    def all(self, alive: bool = True) -> None:
        for d in ("arm", "hand", "camera"):
            self.set(d, alive)


class Rig:
    """Everything a Supervisor needs, faked, in one place."""

    def __init__(self, cell: str = "c1", settings: Settings | None = None) -> None:
        self.world = World()
        self.gate = Gate()
        self.arm = FakeArm(self.world, self.gate)
        self.hand = FakeHand(self.world, self.gate, self.arm)
        self.camera = FakeCamera(self.world, self.gate)
        self.features = FakeFeatures(self.world)
        self.policy = FakePolicy()
        self.presence = FakePresence(cell)
        self.config = Config()
        self.config.cell.cell_id = cell
        self.settings = settings or Settings()

    def kwargs(self) -> dict[str, Any]:
        return {"settings": self.settings, "features": self.features, "arm": self.arm,
                "hand": self.hand, "camera": self.camera, "presence": self.presence,
                "camera_model": self.world.cam}


def device_error(device: str = "arm") -> DeviceError:
    return DeviceError(f"{device} broke", device=device)
