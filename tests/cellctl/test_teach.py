"""cellctl teach: the durable demonstration CSV, the teleop follower, the action recorded at the
grasp, and end to end two processes (a sim cell and `cellctl teach --teacher sim`) whose
demonstration set `cellctl train` accepts."""

from __future__ import annotations

import asyncio
import csv
import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cellctl.core import aio
from cellctl.core.bus import free_port, loopback_pair, open_session
from cellctl.core.config import Config
from cellctl.core.errors import DataError, DeviceError
from cellctl.core.geometry import top_grasp_rotation
from cellctl.core.keys import Keys
from cellctl.settings import Settings
from cellctl.skills.motion import UNKNOWN_DISTANCE, release_position
from cellctl.skills.scene import Scene
from cellctl.teach import (
    LABEL_COLUMNS,
    DemoWriter,
    TeachSession,
    TeachSettings,
    grasp_action,
    labels_path,
    wait_for_devices,
)
from drivers.messages import ArmState, CloseResult, DepthFrame, TactileSample, TeleopInput
from drivers.reflex.tactile import significant_pressure
from policies.camera import CameraModel
from policies.columns import DEMO_COLUMNS
from policies.dataset import load_demos
from policies.features import FeatureError

REPO = Path(__file__).resolve().parents[2]
CELLCTL = [sys.executable, "-m", "cellctl.cli"]


def _row(k: int) -> tuple[np.ndarray, np.ndarray]:
    state = np.array([550.0 + k, -20.0, 90, 90, 220, 140, 1.0, 0.0, 100, 100, 80, 130])
    r = top_grasp_rotation(np.pi / 2)
    action = np.concatenate([[560.0 + k, -20.0, 85.0], r[:, 2], r[:, 0], r[:, 1],
                             [0.4, 0.3], [30.0 + k, 31.0, 29.0]])
    return state, action


# ---------------------------------------------------------------------- durable CSV

_CHILD = """
import sys, time
import numpy as np
sys.path.insert(0, {repo!r})
from tests.cellctl.test_teach import _row
from cellctl.teach import DemoWriter
w = DemoWriter(sys.argv[1]).open()
for k in range(int(sys.argv[2])):
    s, a = _row(k)
    row = w.write_demo(s, a)
    w.write_label(row, k, "teach:1", "success", "consistent")
    print("done", row, flush=True)
print("demonstrating", flush=True)
time.sleep(60)  # the demonstration in progress when the process is killed
"""


def test_kill_mid_demonstration_keeps_every_finished_row(tmp_path: Path) -> None:
    out = tmp_path / "demos.csv"
    child = subprocess.Popen([sys.executable, "-c", _CHILD.format(repo=str(REPO)), str(out),
                              "4"], stdout=subprocess.PIPE, text=True, cwd=REPO)
    assert child.stdout is not None
    finished = []
    for line in child.stdout:
        if line.startswith("done"):
            finished.append(int(line.split()[1]))
        if line.startswith("demonstrating"):
            break
    os.kill(child.pid, signal.SIGKILL)
    child.wait(10)
    assert finished == [0, 1, 2, 3]
    demos = load_demos(out)
    assert len(demos) == 4
    np.testing.assert_allclose(demos.states[3], _row(3)[0])
    np.testing.assert_allclose(demos.actions[3], _row(3)[1])
    lines = out.read_text().splitlines()
    assert lines[0].split(",") == list(DEMO_COLUMNS)
    assert out.read_text().endswith("\n")
    with open(labels_path(out)) as fh:
        labels = list(csv.DictReader(fh))
    assert [r["row"] for r in labels] == ["0", "1", "2", "3"]
    # a new session appends after the finished rows, numbering on
    with DemoWriter(out) as w:
        assert w.rows == 4
        assert w.write_demo(*_row(4)) == 4
    assert len(load_demos(out)) == 5


def test_torn_last_row_is_cut_on_open(tmp_path: Path) -> None:
    out = tmp_path / "demos.csv"
    with DemoWriter(out) as w:
        w.write_demo(*_row(0))
        w.write_demo(*_row(1))
    whole = out.read_bytes()
    with open(out, "ab") as fh:  # what a crash inside write() can leave
        fh.write(b"551.0,-20.0,90.0,9")
    with DemoWriter(out) as w:
        assert w.rows == 2
        assert w.csv.truncated == len(b"551.0,-20.0,90.0,9")
        w.write_demo(*_row(2))
    assert out.read_bytes().startswith(whole)
    assert len(load_demos(out)) == 3


@pytest.mark.parametrize(("header", "why"), [
    (list(DEMO_COLUMNS[:-1]), "a column missing"),
    ([*list(DEMO_COLUMNS[1:]), DEMO_COLUMNS[0]], "columns reordered"),
    ([*list(DEMO_COLUMNS), "note"], "an extra column"),
    (["a", "b"], "another file"),
])
def test_existing_csv_with_another_header_is_refused(tmp_path: Path, header: list[str],
                                                     why: str) -> None:
    out = tmp_path / "demos.csv"
    out.write_text(",".join(header) + "\n1,2\n")
    before = out.read_bytes()
    with pytest.raises(DataError, match="different header"):
        DemoWriter(out).open()
    assert out.read_bytes() == before, why
    assert not labels_path(out).exists()


def test_labels_of_a_deleted_csv_are_set_aside(tmp_path: Path) -> None:
    out = tmp_path / "demos.csv"
    with DemoWriter(out) as w:
        w.write_label(w.write_demo(*_row(0)), 0, "teach:1", "success")
    old = labels_path(out).read_text()
    out.unlink()  # teach again from scratch
    with DemoWriter(out) as w:
        w.write_label(w.write_demo(*_row(1)), 0, "teach:2", "failed")
        assert w.set_aside is not None
    assert w.set_aside.read_text() == old
    with open(labels_path(out)) as fh:
        assert [r["lettuce"] for r in csv.DictReader(fh)] == ["teach:2"]


def test_labels_file_with_another_header_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "demos.csv"
    labels_path(out).write_text("row,label\n")
    with pytest.raises(DataError, match="labels file"):
        DemoWriter(out).open()


@pytest.mark.parametrize(("make", "match"), [
    (lambda p: p / "missing" / "demos.csv", "does not exist"),
    (lambda p: p, "is a directory"),
])
def test_unwritable_output_is_a_clear_error(tmp_path: Path, make: Any, match: str) -> None:
    with pytest.raises(DataError, match=match):
        DemoWriter(make(tmp_path)).open()


def test_non_finite_demonstration_is_not_written(tmp_path: Path) -> None:
    s, a = _row(0)
    a[14] = np.nan
    with DemoWriter(tmp_path / "d.csv") as w, pytest.raises(DataError, match="NaN"):
        w.write_demo(s, a)
    assert (tmp_path / "d.csv").read_text().count("\n") == 1  # the header only


# ---------------------------------------------------------------------- fakes

H, W = 424, 512
TABLE = 1100


class FakeArm:
    """Moves arrive when the test lets them (``gate``), so moves can be overtaken."""

    def __init__(self, gated: bool = False) -> None:
        self.moves: list[np.ndarray] = []
        self.gated = gated
        self.gate = asyncio.Event()
        self.started = asyncio.Event()
        self.pos = np.array([350.0, 100.0, 450.0])
        self.rot = top_grasp_rotation(0.0)

    async def move(self, cmd: Any, timeout: float | None = None) -> ArmState:
        self.moves.append(np.asarray(cmd.position, float).copy())
        self.started.set()
        if self.gated:
            await self.gate.wait()
            self.gate.clear()
        self.pos, self.rot = np.asarray(cmd.position, float), np.asarray(cmd.rotation, float)
        return ArmState(stamp=0.0, position=self.pos.copy(), rotation=self.rot.copy())

    async def stop(self) -> None:
        pass

    async def reset(self) -> None:
        pass


class FakeHand:
    def __init__(self) -> None:
        self.calls: list[str] = []
        self.close_cmd: Any = None
        self._stop = asyncio.Event()

    async def close_until(self, cmd: Any, timeout: float | None = None) -> CloseResult:
        self.calls.append("close")
        self.close_cmd = cmd
        await self._stop.wait()  # held: ends when the teacher releases close
        self._stop.clear()
        z = np.zeros(3)
        return CloseResult("stopped", -1, 0.0, 0, np.zeros((3, 9), np.float32), z,
                           np.zeros(3, np.float32), z, z)

    async def stop(self) -> None:
        self.calls.append("stop")
        self._stop.set()

    async def open(self) -> None:
        self.calls.append("open")

    async def preshape(self, angle: float) -> None:
        self.calls.append(f"preshape {angle:.2f}")


class FakeCamera:
    def __init__(self) -> None:
        self.seq = 0
        self.scene = "pick"  # pick: lettuce on the table | place: at the place point

    def _frame(self, value: int, reference: bool = False) -> DepthFrame:
        self.seq += 1
        d = np.full((H, W), TABLE, np.uint16)
        d[0, 0] = value  # the fake features read which scene this is
        return DepthFrame(stamp=0.0, seq=self.seq, depth=d, reference=reference)

    async def capture(self, color: bool = True, timeout: float | None = None) -> DepthFrame:
        return self._frame(2 if self.scene == "place" else 1)

    async def reference(self, timeout: float | None = None) -> DepthFrame:
        return self._frame(0, reference=True)


class FakeFeatures:
    STATE = np.array([560.0, -30.0, 95, 95, 230, 150, 0.0, 1.0, 110, 110, 85, 140])

    def __init__(self, fail: str = "") -> None:
        self.fail = fail
        self.scene: Scene | None = None

    def extract_state(self, depth: Any, reference: Any, camera: Any) -> Any:
        if self.fail:
            raise FeatureError(f"fake: {self.fail}", reason=self.fail)  # type: ignore[arg-type]
        return type("F", (), {"state": self.STATE.copy()})()

    def height_image(self, depth: Any, reference: Any, camera: Any) -> Any:
        assert self.scene is not None
        x, y = self.scene.table_xy
        centre = (550.0, 480.0) if depth[0, 0] == 2 else (560.0, -30.0)
        return np.where((x - centre[0]) ** 2 + (y - centre[1]) ** 2 < 60.0 ** 2, 80.0, 0.0)

    def find_blobs(self, height: Any) -> list[int]:
        return [1] if np.any(np.nan_to_num(height) > 10) else []


def _session(tmp_path: Path, features: FakeFeatures | None = None, gated: bool = False
             ) -> tuple[TeachSession, FakeArm, FakeHand, FakeCamera, DemoWriter]:
    arm, hand, cam = FakeArm(gated), FakeHand(), FakeCamera()
    features = features or FakeFeatures()
    writer = DemoWriter(tmp_path / "demos.csv").open()
    ts = TeachSession(None, Keys("t1"), writer, settings=Settings(), teach=TeachSettings(),
                      arm=arm, hand=hand, camera=cam, features=features,
                      camera_model=CameraModel())
    features.scene = ts.scene
    return ts, arm, hand, cam, writer


def _inp(seq: int, pos: Any, **kw: Any) -> TeleopInput:
    return TeleopInput(stamp=float(seq), seq=seq, position=np.asarray(pos, float),
                       rotation=kw.pop("rotation", top_grasp_rotation(np.pi / 2)), **kw)


# ---------------------------------------------------------------------- follower

async def test_follower_latest_target_wins(tmp_path: Path) -> None:
    ts, arm, *_ = _session(tmp_path, gated=True)
    ts.phase = "following"
    follow = asyncio.create_task(ts._follow())
    rot = top_grasp_rotation(0.3)
    targets = [np.array([500.0, 0.0, 300.0 - 10 * k]) for k in range(6)]
    ts.submit(targets[0], rot)
    await aio.wait_for(arm.started.wait(), 2)
    for t in targets[1:]:  # the arm is still on its way to targets[0]
        ts.submit(t, rot)
        await asyncio.sleep(0)
    arm.gate.set()  # arrive at targets[0]; the next move must go to the newest target only
    for _ in range(50):
        await asyncio.sleep(0.001)
        if len(arm.moves) == 2:
            break
    arm.gate.set()
    await asyncio.sleep(0.01)
    # a repeat of the target it is at sends nothing (deadband)
    ts.submit(targets[-1] + 0.1, rot)
    await asyncio.sleep(0.01)
    follow.cancel()
    assert [m.tolist() for m in arm.moves] == [targets[0].tolist(), targets[-1].tolist()]


async def test_follower_ignores_targets_while_placing(tmp_path: Path) -> None:
    ts, arm, *_ = _session(tmp_path)
    ts.phase = "placing"
    follow = asyncio.create_task(ts._follow())
    ts.submit(np.array([500.0, 0.0, 300.0]), top_grasp_rotation(0.0))
    await asyncio.sleep(0.01)
    follow.cancel()
    assert arm.moves == []


# ---------------------------------------------------------------------- one demonstration

def _tactile(preshape: float, seed: int) -> TactileSample:
    rng = np.random.default_rng(seed)
    p = rng.uniform(-2, 60, (3, 9)).astype(np.float32)
    return TactileSample(stamp=1.0, seq=7, pressure=p, contact=p > 5,
                         flex=np.array([0.9, 0.95, 1.0], np.float32), preshape=preshape)


async def _demonstrate(ts: TeachSession, arm: FakeArm, hand: FakeHand, cam: FakeCamera,
                       grasp_pos: np.ndarray, rot: np.ndarray, flex: float, pre: float,
                       tactile: TactileSample) -> None:
    follow = asyncio.create_task(ts._follow())
    await ts.prepare()
    ts.phase = "idle"
    above = grasp_pos + np.array([0.0, 0.0, 120.0])
    await ts.handle(_inp(1, above, rotation=rot, preshape=pre, flex=flex))
    await asyncio.sleep(0.01)
    await ts.handle(_inp(2, grasp_pos, rotation=rot, preshape=pre, flex=flex))
    await asyncio.sleep(0.01)
    await ts.handle(_inp(3, grasp_pos, rotation=rot, preshape=pre, flex=flex, close=True))
    await asyncio.sleep(0.01)
    ts.tactile = tactile  # the latest sample on the stream when the teacher lets go
    await ts.handle(_inp(4, grasp_pos, rotation=rot, preshape=pre, flex=flex))
    ts.tactile = tactile
    await ts.handle(_inp(5, grasp_pos, rotation=rot, preshape=pre, flex=flex, grasp=True))
    # the arm was nudged by the arm state stream after the last move: the pose at the moment
    # of the grasp counts, not the last commanded one
    await ts.handle(_inp(6, grasp_pos, rotation=rot, preshape=pre, flex=flex))
    cam.scene = "place"
    await ts.handle(_inp(7, grasp_pos, rotation=rot, preshape=pre, flex=flex, lift=True))
    assert ts._place_task is not None
    await aio.wait_for(ts._place_task, 5)
    follow.cancel()


async def test_recorded_action_is_the_pose_hand_and_tactile_at_the_grasp(tmp_path: Path
                                                                         ) -> None:
    ts, arm, hand, cam, writer = _session(tmp_path)
    rot = top_grasp_rotation(np.pi / 2 + 0.2)
    grasp_pos = np.array([560.0, -30.0, 80.0])
    tac = _tactile(0.35, 1)
    await _demonstrate(ts, arm, hand, cam, grasp_pos, rot, flex=0.45, pre=0.35, tactile=tac)
    writer.close()
    (d,) = ts.demos
    assert d.outcome == "success", d.reason
    assert d.row == 0
    assert set(d.images) == {"initial", "grasp", "before_release", "after_return"}
    # the close ran edge-enforced with every threshold just under the hard ceiling and the
    # requested pre-curl, and releasing close stopped it
    ceiling = Settings().supervisor.pressure_ceiling
    np.testing.assert_allclose(hand.close_cmd.thresholds,
                               ceiling - TeachSettings().ceiling_margin)
    assert hand.close_cmd.ceiling == ceiling and hand.close_cmd.flex_start == 0.45
    assert hand.calls.index("stop") > hand.calls.index("close")
    demos = load_demos(tmp_path / "demos.csv")
    np.testing.assert_allclose(demos.states[0], FakeFeatures.STATE)
    a = demos.actions[0]
    np.testing.assert_allclose(a[:3], grasp_pos)
    np.testing.assert_allclose(a[3:6], rot[:, 2])  # d1 = tool z
    np.testing.assert_allclose(a[6:9], rot[:, 0])  # d2 = tool x (closing axis)
    np.testing.assert_allclose(a[9:12], rot[:, 1])  # d3
    assert a[12] == pytest.approx(0.45)  # f: the pre-curl before closing
    assert a[13] == pytest.approx(0.35)  # pre: from the joint state
    np.testing.assert_allclose(a[14:], significant_pressure(tac.pressure.astype(float)))
    np.testing.assert_allclose(a, grasp_action(
        ArmState(0.0, grasp_pos, rot), tac, 0.45))
    # carried to the place point and released above it, then home
    pp = np.array(Settings().layout.place_point)
    assert any(np.allclose(m[:2], pp[:2]) for m in arm.moves)
    assert np.allclose(arm.moves[-1], Settings().layout.home_position)
    with open(labels_path(tmp_path / "demos.csv")) as fh:
        (lab,) = list(csv.DictReader(fh))
    assert lab["row"] == "0" and lab["outcome"] == "success"


async def test_teaching_moves_and_releases_as_the_supervisor_does(tmp_path: Path) -> None:
    """One motion skill: every move's deadline is the arm's deadline + 2 x travel time, and
    the release clears the fingertips as the supervisor's does (+ teaching's clearance)."""
    ts, arm, hand, cam, _writer = _session(tmp_path)
    timeouts: list[tuple[np.ndarray, float, float]] = []
    move = arm.move

    async def timed(cmd: Any, timeout: float | None = None) -> ArmState:
        assert timeout is not None
        timeouts.append((np.asarray(cmd.position, float), float(cmd.speed), timeout))
        return await move(cmd, timeout)

    arm.move = timed  # type: ignore[method-assign]
    rot = top_grasp_rotation(np.pi / 2)
    grasp = np.array([560.0, -30.0, 40.0])  # a low head: the fingers reach below its bottom
    await _demonstrate(ts, arm, hand, cam, grasp, rot, flex=0.3, pre=0.2,
                       tactile=_tactile(0.2, 5))
    lay, teach = Settings().layout, TeachSettings()
    release = release_position(lay, grasp[2], rot, teach.place_clearance)
    assert release[2] == pytest.approx(lay.finger_length + lay.place_height
                                       + teach.place_clearance)
    assert any(np.allclose(p, release) for p, _, _ in timeouts)
    deadline = Config().arm.deadline
    assert timeouts[0][2] == pytest.approx(deadline + 2 * UNKNOWN_DISTANCE / timeouts[0][1])
    for (a, _, _), (b, speed, timeout) in itertools.pairwise(timeouts):
        assert timeout == pytest.approx(deadline + 2 * float(np.linalg.norm(b - a)) / speed)


async def test_next_demonstration_starts_only_when_the_controller_moves(tmp_path: Path
                                                                       ) -> None:
    ts, arm, hand, cam, _writer = _session(tmp_path)
    rot = top_grasp_rotation(np.pi / 2)
    pos = np.array([560.0, -30.0, 80.0])
    await _demonstrate(ts, arm, hand, cam, pos, rot, flex=0.3, pre=0.2,
                       tactile=_tactile(0.2, 4))
    assert ts.phase == "idle" and len(ts.demos) == 1
    captures = cam.seq
    # the device keeps streaming where the teacher left it, lift released: no new demonstration
    for k in range(8, 12):
        await ts.handle(_inp(k, pos + np.array([3.0, -2.0, 1.0]), rotation=rot))
    assert ts.phase == "idle" and cam.seq == captures
    await ts.handle(_inp(12, pos + np.array([0.0, 0.0, 60.0]), rotation=rot))
    assert ts.phase == "following"
    assert cam.seq == captures + 1  # the initial image of demonstration 2
    assert ts._demo is not None and ts._demo.index == 1


@pytest.mark.parametrize(("fail", "scene", "outcome", "written"), [
    ("", "place", "success", True),
    ("", "pick", "failed", True),  # verified a failure: still a demonstration (the filter's job)
    ("no_object", "place", "success", False),
    ("cut_by_edge", "place", "success", False),
])
async def test_outcome_and_failed_features(tmp_path: Path, fail: str, scene: str, outcome: str,
                                           written: bool) -> None:
    ts, _arm, _hand, cam, writer = _session(tmp_path, FakeFeatures(fail))
    rot = top_grasp_rotation(np.pi / 2)
    pos = np.array([560.0, -30.0, 80.0])
    follow = asyncio.create_task(ts._follow())
    await ts.prepare()
    ts.phase = "idle"
    await ts.handle(_inp(1, pos, rotation=rot))
    ts.tactile = _tactile(0.2, 2)
    await ts.handle(_inp(2, pos, rotation=rot, grasp=True))
    cam.scene = scene
    await ts.handle(_inp(3, pos, rotation=rot, lift=True))
    assert ts._place_task is not None
    await aio.wait_for(ts._place_task, 5)
    follow.cancel()
    writer.close()
    (d,) = ts.demos
    assert d.outcome == outcome
    assert d.written is written
    rows = (tmp_path / "demos.csv").read_text().splitlines()
    assert len(rows) == 1 + int(written)
    with open(labels_path(tmp_path / "demos.csv")) as fh:
        (lab,) = list(csv.DictReader(fh))
    assert list(lab) == list(LABEL_COLUMNS)
    assert lab["row"] == ("0" if written else "")
    if fail:
        assert fail in lab["reason"]


async def test_lift_without_grasp_and_release_withdraws(tmp_path: Path) -> None:
    ts, _arm, hand, _cam, _writer = _session(tmp_path)
    pos = np.array([560.0, -30.0, 80.0])
    await ts.prepare()
    ts.phase = "idle"
    await ts.handle(_inp(1, pos))
    await ts.handle(_inp(2, pos, lift=True))  # nothing recorded: lift is refused
    assert ts.phase == "following" and ts._place_task is None
    ts.tactile = _tactile(0.2, 3)
    await ts.handle(_inp(3, pos, grasp=True))
    assert ts._demo is not None and ts._demo.action is not None
    await ts.handle(_inp(4, pos, release=True))  # let go: the grasp is withdrawn
    assert ts._demo.action is None and "open" in hand.calls


async def test_no_devices_on_the_bus_names_them() -> None:
    a, _ = loopback_pair()
    with open_session(a) as s, pytest.raises(DeviceError,
                                             match=r"arm, hand, camera.*cellctl sim"):
        await wait_for_devices(s, Keys("nobody"), 0.3)


# ---------------------------------------------------------------------- end to end

@pytest.mark.timeout(120)
async def test_teach_sim_in_process(tmp_path: Path) -> None:
    from cellctl.core.bus import BusConfig
    from cellctl.core.config import Config
    from cellctl.sim_teacher import teach_sim
    from drivers.simcell import sim_cell

    cfg = Config()
    async with sim_cell(cfg, rate=10.0, seed=2) as cell:
        with open_session(BusConfig(connect=list(cell.bus.listen))) as s:
            rep = await teach_sim(s, Keys(cfg.cell.cell_id), tmp_path / "d.csv", n=3,
                                  inconsistent=0.0, seed=1, world=cell.world,
                                  log_dir=tmp_path / "log")
    assert rep.n_demos == 3 and set(rep.by_label) == {"consistent"}
    assert rep.n_written == len(load_demos(tmp_path / "d.csv")) >= 2
    assert rep.labels == labels_path(tmp_path / "d.csv") and len(rep.logs) == 1
    assert rep.logs[0].exists() and rep.wall_per_demo > 0
    assert len(rep.demos) == 3 and all(d["sim_outcome"] for d in rep.demos)


def _wait_port(port: int, proc: subprocess.Popen[Any], timeout: float = 20.0) -> None:
    import socket

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"cellctl sim exited with {proc.returncode}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError("cellctl sim did not listen")


@pytest.mark.timeout(240)
def test_two_processes_teach_a_set_that_train_accepts(tmp_path: Path) -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    sim = subprocess.Popen([*CELLCTL, "sim", "--listen", ep, "--rate", "10", "--cell", "e2e",
                            "--log-level", "error"], cwd=REPO, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    out = tmp_path / "demos.csv"
    n = 25
    try:
        _wait_port(port, sim)
        t0 = time.monotonic()
        teach = subprocess.run(
            [*CELLCTL, "teach", "--teacher", "sim", "--connect", ep, "--cell", "e2e",
             "--n", str(n), "--inconsistent", "0.25", "--seed", "5", "--out", str(out),
             "--log", str(tmp_path / "log"), "--log-level", "error"],
            cwd=REPO, env=env, capture_output=True, text=True, timeout=200)
        wall = time.monotonic() - t0
    finally:
        sim.send_signal(signal.SIGINT)
        try:
            sim.wait(15)
        except subprocess.TimeoutExpired:
            sim.kill()
    assert teach.returncode == 0, teach.stderr[-2000:]
    progress = [ln for ln in teach.stdout.splitlines() if ln.startswith("demo ")]
    assert len(progress) == n
    with open(labels_path(out)) as fh:
        labels = list(csv.DictReader(fh))
    assert len(labels) == n
    demos = load_demos(out)
    written = [lab for lab in labels if lab["row"]]
    assert len(demos) == len(written) >= 19
    assert [int(lab["row"]) for lab in written] == list(range(len(demos)))
    planted = {int(lab["row"]) for lab in written if lab["teacher_label"] != "consistent"}
    assert all(lab["teacher_label"] for lab in labels)
    assert planted, "the seed should plant inconsistent demonstrations"
    logs = list((tmp_path / "log").glob("*.mcap"))
    assert len(logs) == 1
    _check_log(logs[0], len(demos), n)
    # `cellctl train` accepts it (small options: no augmentation)
    model = tmp_path / "model"
    tr = subprocess.run([*CELLCTL, "train", str(out), "--out", str(model), "--no-augment"],
                        cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert tr.returncode == 0, tr.stderr[-2000:]
    report = json.loads((model / "report.json").read_text())
    assert report["n_demos"] == len(demos)
    rejected = set(report["rejected"])
    hit = len(rejected & planted)
    ok = {k: [lab["outcome"] == "success" for lab in labels
              if (lab["teacher_label"] == "consistent") == k] for k in (True, False)}
    sim_ok = {k: [lab["sim_outcome"] == "success" for lab in labels
                  if (lab["teacher_label"] == "consistent") == k] for k in (True, False)}
    assert all(lab["sim_outcome"] for lab in labels)
    print(f"\nteach e2e: {n} demos in {wall:.1f} s wall at rate 10 "
          f"({wall / n:.2f} s/demo incl. start-up); written {len(demos)}; "
          f"verified success consistent {sum(ok[True])}/{len(ok[True])}, "
          f"inconsistent {sum(ok[False])}/{len(ok[False])} (sim truth, bruises count: "
          f"{sum(sim_ok[True])}/{len(ok[True])}, {sum(sim_ok[False])}/{len(ok[False])}); "
          f"filter rejected {sorted(rejected)} "
          f"planted {sorted(planted)}: precision {hit}/{len(rejected)}, "
          f"recall {hit}/{len(planted)}")


def _check_log(path: Path, n_written: int, n: int) -> None:
    from mcap.reader import make_reader

    topics: dict[str, int] = {}
    with open(path, "rb") as fh:
        for _schema, channel, _msg in make_reader(fh).iter_messages():
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
    assert topics.get("/cell/cycle") == n  # one outcome per demonstration
    assert topics.get("/cell/action", 0) >= n_written
    assert topics.get("/cell/state", 0) >= n_written
    assert topics.get("/hand/tactile", 0) > 0
    assert topics.get("/camera/depth", 0) >= 4 * n_written  # the four moments


# ---------------------------------------------------------------------- command line

@pytest.mark.parametrize(("args", "match"), [
    (["--teacher", "robot"], "--teacher must be sim or teleop"),
    (["--inconsistent", "1.5"], "--inconsistent"),
    (["--n", "0"], "--n must be >= 1"),
    ([], "no bus endpoint"),
    (["--connect", "tcp/127.0.0.1:1", "--out-bad-header"], "different header"),
])
def test_teach_command_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                              args: list[str], match: str) -> None:
    from cellctl.cli import main

    out = tmp_path / "demos.csv"
    if "--out-bad-header" in args:
        args = [a for a in args if a != "--out-bad-header"]
        out.write_text("x_a,y_a\n1,2\n")
    before = out.read_bytes() if out.exists() else None
    code = main(["teach", "--out", str(out), *args])
    assert code == 2
    assert (out.read_bytes() if out.exists() else None) == before  # nothing written
    assert not labels_path(out).exists()
    err = capsys.readouterr().err
    assert err.startswith("error: ") and match in err, err
