"""Per-run MCAP recording of every cycle, with Foxglove's well-known schemas (opens in Foxglove
with no plug-in) plus named JSON-schema channels for the cell's own vectors.

One recording per run and cell: ``<dir>/<cell>_<run>_<NNN>.mcap``, rotated by size or cycle
count. While a file is written it is named ``….mcap.active`` and flock-ed; a closed file is
renamed to ``….mcap``. A chunk is closed and flushed at the end of every cycle, so a crash loses
at most the cycle in progress; leftover ``.active`` files nobody holds are salvaged on start-up
(see ``cellctl.mcap_io.recover``).

Foxglove's 3-D conventions are metres: poses, transforms and scene primitives are converted
from the cell's millimetres; the JSON channels keep millimetres (their schemas say so).
"""

from __future__ import annotations

import fcntl
import json
import os
import platform
import time
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
from foxglove import Channel, Context
from foxglove.channels import (
    CompressedImageChannel,
    FrameTransformsChannel,
    LogChannel,
    PoseInFrameChannel,
    RawImageChannel,
    SceneUpdateChannel,
)
from foxglove.mcap import MCAPCompression, MCAPWriteOptions, MCAPWriter
from foxglove.messages import (
    Color,
    CompressedImage,
    CubePrimitive,
    FrameTransform,
    FrameTransforms,
    Log,
    LogLevel,
    Pose,
    PoseInFrame,
    Quaternion,
    RawImage,
    SceneEntity,
    SceneUpdate,
    Timestamp,
    Vector3,
)

from cellctl.core import log as cell_log
from cellctl.core.errors import DataError
from cellctl.mcap_io import RecoverResult, recover
from cellctl.settings import RecorderSettings
from policies.columns import ACTION_COLUMNS, STATE_COLUMNS

#: topic → schema name, as written (the layout file and the tests use this table)
TOPICS: dict[str, str] = {
    "/camera/depth": "foxglove.RawImage",
    "/camera/color": "foxglove.CompressedImage",
    "/tf": "foxglove.FrameTransforms",
    "/gripper/predicted": "foxglove.PoseInFrame",
    "/gripper/actual": "foxglove.PoseInFrame",
    "/scene": "foxglove.SceneUpdate",
    "/log": "foxglove.Log",
    "/cell/state": "cellctl.State",
    "/cell/action": "cellctl.Action",
    "/hand/tactile": "cellctl.Tactile",
    "/cell/transition": "cellctl.Transition",
    "/cell/cycle": "cellctl.CycleSummary",
    "/ctl/command": "cellctl.Command",
}

_NUM = {"type": "number"}
_STR = {"type": "string"}
_INT = {"type": "integer"}


def _obj(title: str, description: str, props: Mapping[str, Any]) -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object",
            "properties": dict(props)}


SCHEMAS: dict[str, dict[str, Any]] = {
    "/cell/state": _obj("cellctl.State", "12-dim state s (paper §V-C), mm / unitless; score: "
                        "state-space one-class SVM decision value (< 0 = out of distribution)",
                        {"cycle": _INT, "score": _NUM, **{c: _NUM for c in STATE_COLUMNS}}),
    "/cell/action": _obj("cellctl.Action", "17-dim action a (paper §V-C): p mm, d unit vectors, "
                         "f/pre rad, spt raw counts",
                         {"cycle": _INT, **{c: _NUM for c in ACTION_COLUMNS}}),
    "/hand/tactile": _obj("cellctl.Tactile", "every ReFlex hand sample (40 Hz): raw counts",
                          {"stamp": _NUM, "seq": _INT,
                           "finger_1": {"type": "array", "items": _NUM},
                           "finger_2": {"type": "array", "items": _NUM},
                           "finger_3": {"type": "array", "items": _NUM},
                           "spt": {"type": "array", "items": _NUM},
                           "flex": {"type": "array", "items": _NUM},
                           "preshape": _NUM, "closing": {"type": "boolean"}}),
    "/cell/transition": _obj("cellctl.Transition", "a state machine transition",
                             {"cycle": _INT, "event": _STR, "source": _STR, "target": _STR}),
    "/cell/cycle": _obj("cellctl.CycleSummary", "one cycle: outcome, fault, phase durations (s); "
                        "the close's end: reason, finger, significant pressure and overshoot "
                        "(raw counts)",
                        {"cycle": _INT, "outcome": _STR, "fault": _STR, "note": _STR,
                         "duration_s": _NUM, "score": _NUM, "second_line": _STR,
                         "hold_reliefs": _INT, "hold_peak": _NUM,
                         "phases": {"type": "object", "additionalProperties": _NUM},
                         "close_reason": _STR, "close_finger": _INT,
                         "close_spt": {"type": "array", "items": _NUM},
                         "close_overshoot": {"type": "array", "items": _NUM}}),
    "/ctl/command": _obj("cellctl.Command", "an operator command and its outcome",
                         {"verb": _STR, "sender": _STR, "claimed_sender": _STR,
                          "authenticated": {"type": "boolean"}, "via": _STR,
                          "ok": {"type": "boolean"},
                          "message": _STR, "state_before": _STR, "state_after": _STR}),
}

_LEVELS = {"debug": LogLevel.Debug, "info": LogLevel.Info, "warning": LogLevel.Warning,
           "error": LogLevel.Error, "critical": LogLevel.Fatal}


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in ("cellctl", "eclipse-zenoh", "foxglove-sdk", "mcap", "numpy",
                 "python-statemachine", "scikit-learn"):
        try:
            out[dist] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            out[dist] = "?"
    return out


def quaternion(r: Any) -> Quaternion:
    """Rotation matrix → unit quaternion (Shepperd's method, stable for every rotation)."""
    m = np.asarray(r, dtype=float)
    t = np.trace(m)
    if t > 0:
        s = 2.0 * np.sqrt(t + 1.0)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, \
            (m[1, 0] - m[0, 1]) / s
    else:
        i = int(np.argmax(np.diag(m)))
        if i == 0:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, \
                (m[0, 2] + m[2, 0]) / s
        elif i == 1:
            s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, \
                (m[1, 2] + m[2, 1]) / s
        else:
            s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, \
                (m[1, 2] + m[2, 1]) / s, 0.25 * s
    return Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def _v3_m(p_mm: Any) -> Vector3:
    p = np.asarray(p_mm, dtype=float) / 1000.0
    return Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _pose_m(position_mm: Any, rotation: Any) -> Pose:
    return Pose(position=_v3_m(position_mm), orientation=quaternion(rotation))


def _ts(ns: int) -> Timestamp:
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _now_ns() -> int:
    return time.time_ns()


@dataclass
class FileInfo:
    path: Path
    cycles: int = 0


class Recorder:
    """Writes one run of one cell. Methods are cheap and synchronous (the SDK's writer is
    native code); ``end_cycle`` closes the chunk and rotates when due.

    Log times are wall-clock ns (what Foxglove's timeline shows); device stamps (the cell's
    clock, sim seconds under an accelerated sim) stay in the JSON payloads.
    """

    def __init__(self, directory: str | Path, settings: RecorderSettings, *, cell_id: str,
                 run_id: str | None = None, metadata: Mapping[str, Mapping[str, str]] | None
                 = None) -> None:
        self.dir = Path(directory)
        self.settings = settings
        self.cell_id = cell_id
        self.run_id = run_id or time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        self.metadata = {k: dict(v) for k, v in (metadata or {}).items()}
        self.files: list[Path] = []
        self.recovered: list[RecoverResult] = []
        self._ctx = Context()
        self._writer: MCAPWriter | None = None
        self._lock_fd: int | None = None
        # why the recording stopped (a write failed, e.g. the disk is full): "" while healthy;
        # the supervisor stops cycling until a fresh file can be opened (``reopen``)
        self.failed = ""
        self._current: FileInfo | None = None
        self._index = 0
        self._sinks: list[Any] = []  # live viewers on the same context (cellctl.live)
        self._log = cell_log.get("cellctl.recorder", cell=cell_id)
        c = self._ctx
        self.depth = RawImageChannel("/camera/depth", context=c)
        self.color = CompressedImageChannel("/camera/color", context=c)
        self.tf = FrameTransformsChannel("/tf", context=c)
        self.pose_predicted = PoseInFrameChannel("/gripper/predicted", context=c)
        self.pose_actual = PoseInFrameChannel("/gripper/actual", context=c)
        self.scene = SceneUpdateChannel("/scene", context=c)
        self.logs = LogChannel("/log", context=c)
        self.json: dict[str, Channel] = {t: Channel(t, schema=s, context=c)
                                         for t, s in SCHEMAS.items()}

    # ---------------------------------------------------------------- files
    def open(self) -> None:
        if not self.settings.enabled:
            return  # channels without a sink drop what they are given
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise DataError(f"cannot create the recording directory {self.dir}: "
                            f"{err.strerror}", path=str(self.dir)) from err
        if self.settings.recover_on_start:
            self.recovered = recover_leftovers(self.dir)
        self._open_next()

    def _open_next(self) -> None:
        while True:  # a restart within the same second must not reuse (and later replace)
            final = self.dir / f"{self.cell_id}_{self.run_id}_{self._index:03d}.mcap"
            active = final.with_name(final.name + ".active")  # the salvaged file of a crash
            self._index += 1
            if not (final.exists() or active.exists()):
                break
        comp = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4,
                "none": None}[self.settings.compression]
        opts = MCAPWriteOptions(compression=comp, chunk_size=self.settings.chunk_size or None,
                                profile="", compression_threads=0)
        try:
            self._writer = foxglove.open_mcap(active, context=self._ctx, writer_options=opts,
                                              allow_overwrite=False)
        except Exception as err:
            raise DataError(f"cannot open recording {active}: {err}", path=str(active)) from err
        # a recording holds the run's configuration and every command's sender: the cell's
        # user and group only, whatever the umask
        os.chmod(active, 0o640)
        fd = os.open(active, os.O_RDONLY)
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # tells recover_leftovers "in use"
        self._lock_fd = fd
        self._current = FileInfo(active)
        meta = {"cell_id": self.cell_id, "run_id": self.run_id,
                "file_index": str(self._index - 1), **self.metadata.get("cellctl", {})}
        self._writer.write_metadata("cellctl", meta)
        self._writer.write_metadata("versions", versions())
        for name, values in self.metadata.items():
            if name != "cellctl" and values:
                self._writer.write_metadata(name, dict(values))

    def _close_current(self) -> None:
        if self._writer is None or self._current is None:
            return
        self._writer.close()
        self._writer = None
        active = self._current.path
        final = active.with_name(active.name[: -len(".active")])
        os.replace(active, final)
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None
        self.files.append(final)
        self._current = None

    def set_metadata(self, name: str, values: Mapping[str, str]) -> None:
        """Metadata for this and every later file (e.g. the model checksum once loaded)."""
        self.metadata.setdefault(name, {}).update({k: str(v) for k, v in values.items()})
        if self._writer is not None:
            self._writer.write_metadata(name, dict(self.metadata[name]))

    @property
    def path(self) -> Path | None:
        return self._current.path if self._current else None

    def end_cycle(self) -> None:
        """Close the chunk (the cycle is safe on disk) and rotate when a limit is reached."""
        self.flush_cycle()
        self.rotate_if_due()

    def flush_cycle(self) -> None:
        """Close the chunk and flush it to disk. Safe from a worker thread while the loop
        keeps logging (the SDK's writer serialises them)."""
        writer, current = self._writer, self._current
        if writer is None or current is None:
            return
        try:
            writer.flush()
        except Exception as err:  # the SDK's writer refuses every later write: let it go
            self._fail(f"writing {current.path} failed: {err}")
            raise DataError(f"the recording {current.path} could not be written ({err}); "
                            "check the disk's free space", path=str(current.path)) from err
        current.cycles += 1

    def _fail(self, why: str) -> None:
        """Stop writing (every message method checks the writer); the file keeps what was
        flushed and is salvaged by the next ``open``/``reopen`` (its lock is released)."""
        self.failed = why
        self._writer = None
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None
        if self._current is not None:
            self.files.append(self._current.path)
            self._current = None
        self._log.error("recording_failed", reason=why)

    def reopen(self) -> None:
        """After a failed write: salvage what the failed file holds and start a fresh one
        (raises DataError while the disk still refuses)."""
        if not self.failed:
            return
        try:
            if self.settings.recover_on_start:
                self.recovered += recover_leftovers(self.dir)
            self._open_next()
        except (OSError, RuntimeError) as err:
            raise DataError(f"cannot start a new recording in {self.dir}: {err}",
                            path=str(self.dir)) from err
        self.failed = ""

    def rotate_if_due(self) -> None:
        """Start the next file past the size or cycle limit (on the loop: no message may fall
        between two files)."""
        if self._writer is None or self._current is None:
            return
        s = self.settings
        size = self._current.path.stat().st_size
        if size >= s.max_bytes or (s.max_cycles and self._current.cycles >= s.max_cycles):
            self._close_current()
            self._open_next()

    def close(self) -> None:
        self._close_current()
        sinks, self._sinks = self._sinks, []
        for sink in sinks:
            sink.stop()

    # ---------------------------------------------------------------- sinks
    @property
    def context(self) -> Context:
        """The foxglove context every channel logs to (a live server serves it too)."""
        return self._ctx

    @property
    def sinks(self) -> tuple[Any, ...]:
        return tuple(self._sinks)

    def add_sink(self, sink: Any) -> None:
        """Another consumer of this context (a live viewer server, ``stop()``-ped on close):
        messages are then logged even with recording off."""
        self._sinks.append(sink)

    # ---------------------------------------------------------------- messages
    @property
    def active(self) -> bool:
        """Someone takes the messages: the MCAP file or a live viewer."""
        return self._writer is not None or bool(self._sinks)

    def _json(self, topic: str, msg: dict[str, Any], t: int | None) -> None:
        if not self.active:
            return
        self.json[topic].log(msg, log_time=t or _now_ns())

    def transition(self, event: str, source: str, target: str, cycle: int,
                   t: int | None = None) -> None:
        self._json("/cell/transition", {"cycle": cycle, "event": event, "source": source,
                                        "target": target}, t)

    def state(self, cycle: int, state: Any, score: float | None,
              t: int | None = None) -> None:
        msg: dict[str, Any] = {"cycle": cycle, "score": score}
        msg.update({c: float(v) for c, v in zip(STATE_COLUMNS, state, strict=False)})
        self._json("/cell/state", msg, t)

    def action(self, cycle: int, vector: Any, t: int | None = None) -> None:
        msg: dict[str, Any] = {"cycle": cycle}
        msg.update({c: float(v) for c, v in zip(ACTION_COLUMNS, vector, strict=False)})
        self._json("/cell/action", msg, t)

    def tactile(self, sample: Any, spt: Any, t: int | None = None) -> None:
        p = np.asarray(sample.pressure, dtype=float)
        self._json("/hand/tactile", {
            "stamp": float(sample.stamp), "seq": int(sample.seq),
            "finger_1": p[0].tolist(), "finger_2": p[1].tolist(), "finger_3": p[2].tolist(),
            "spt": [float(v) for v in spt], "flex": np.asarray(sample.flex, float).tolist(),
            "preshape": float(sample.preshape), "closing": bool(sample.closing)}, t)

    def cycle(self, summary: dict[str, Any], t: int | None = None) -> None:
        self._json("/cell/cycle", summary, t)

    def command(self, verb: str, sender: str, via: str, ok: bool, message: str,
                state_before: str, state_after: str, t: int | None = None, *,
                claimed_sender: str = "", authenticated: bool = False) -> None:
        # sender: the identity the bus authenticated (authenticated = true), else the claim;
        # claimed_sender: what the caller said it was, kept apart (never trusted)
        self._json("/ctl/command", {"verb": verb, "sender": sender,
                                    "claimed_sender": claimed_sender,
                                    "authenticated": authenticated, "via": via, "ok": ok,
                                    "message": message, "state_before": state_before,
                                    "state_after": state_after}, t)

    def log(self, level: str, message: str, name: str = "cellctl",
            t: int | None = None) -> None:
        if not self.active:
            return
        t = t or _now_ns()
        self.logs.log(Log(timestamp=_ts(t), level=_LEVELS.get(level, LogLevel.Info),
                          message=message, name=name), log_time=t)

    def frame(self, frame: Any, t: int | None = None) -> None:
        """A DepthFrame: depth as 16UC1 (mm, little endian), colour JPEG if present."""
        if not self.active or not self.settings.images:
            return
        t = t or _now_ns()
        depth = np.ascontiguousarray(frame.depth, dtype="<u2")
        h, w = depth.shape
        self.depth.log(RawImage(timestamp=_ts(t), frame_id="camera", width=w, height=h,
                                encoding="16UC1", step=2 * w, data=depth.tobytes()), log_time=t)
        if frame.color_jpeg.size:
            self.color.log(CompressedImage(timestamp=_ts(t), frame_id="camera",
                                           data=frame.color_jpeg.tobytes(), format="jpeg"),
                           log_time=t)

    def transforms(self, base_from_camera: Any, tcp_position: Any, tcp_rotation: Any,
                   t: int | None = None) -> None:
        if not self.active:
            return
        t = t or _now_ns()
        cam = np.asarray(base_from_camera, dtype=float)
        self.tf.log(FrameTransforms(transforms=[
            FrameTransform(timestamp=_ts(t), parent_frame_id="base", child_frame_id="camera",
                           translation=_v3_m(cam[:3, 3]), rotation=quaternion(cam[:3, :3])),
            FrameTransform(timestamp=_ts(t), parent_frame_id="base", child_frame_id="tcp",
                           translation=_v3_m(tcp_position), rotation=quaternion(tcp_rotation)),
        ]), log_time=t)

    def pose(self, which: str, position: Any, rotation: Any, t: int | None = None) -> None:
        if not self.active:
            return
        t = t or _now_ns()
        ch = self.pose_predicted if which == "predicted" else self.pose_actual
        ch.log(PoseInFrame(timestamp=_ts(t), frame_id="base",
                           pose=_pose_m(position, rotation)), log_time=t)

    def scene_update(self, state: Any | None, tcp_position: Any, tcp_rotation: Any,
                     t: int | None = None) -> None:
        """The lettuce as a box from the state (centre x_a y_a, size l_a × w_a × h_a, major axis
        at θ) and the gripper as a small box at the TCP."""
        if not self.active:
            return
        t = t or _now_ns()
        entities = []
        if state is not None and len(state) >= 8:
            s = [float(v) for v in state]
            th = float(np.arctan2(s[7], s[6]))
            c, sn = np.cos(th), np.sin(th)
            rot = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
            entities.append(SceneEntity(
                timestamp=_ts(t), frame_id="base", id="lettuce",
                cubes=[CubePrimitive(pose=_pose_m([s[0], s[1], s[3] / 2.0], rot),
                                     size=_v3_m([max(s[4], 1.0), max(s[5], 1.0),
                                                 max(s[3], 1.0)]),
                                     color=Color(r=0.3, g=0.8, b=0.3, a=0.6))]))
        entities.append(SceneEntity(
            timestamp=_ts(t), frame_id="base", id="gripper",
            cubes=[CubePrimitive(pose=_pose_m(tcp_position, tcp_rotation),
                                 size=_v3_m([90.0, 60.0, 120.0]),
                                 color=Color(r=0.8, g=0.8, b=0.9, a=0.5))]))
        self.scene.log(SceneUpdate(entities=entities), log_time=t)


def _held_by_someone(path: Path) -> bool:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    finally:
        os.close(fd)  # closing releases our probe lock
    return False


def recover_leftovers(directory: str | Path) -> list[RecoverResult]:
    """Salvage every ``*.mcap.active`` in ``directory`` no live writer holds (a crashed run)."""
    out: list[RecoverResult] = []
    log = cell_log.get("cellctl.recorder")
    for p in sorted(Path(directory).glob("*.mcap.active")):
        if _held_by_someone(p):
            continue
        try:
            res = recover(p)
        except DataError as err:
            bad = p.with_name(p.name[: -len(".active")] + ".unrecoverable")
            os.replace(p, bad)
            log.warning("recording_unrecoverable", path=str(p), moved_to=str(bad),
                        reason=err.message)
            continue
        p.unlink()
        log.warning("recording_recovered", path=res.output, messages=res.messages,
                    topics=len(res.topics))
        out.append(res)
    return out


def config_metadata(cfg: Any) -> dict[str, str]:
    """The run's configuration as JSON text, for the ``config`` metadata record."""
    import dataclasses

    def default(o: Any) -> Any:
        if dataclasses.is_dataclass(o) and not isinstance(o, type):
            return dataclasses.asdict(o)
        if isinstance(o, np.ndarray):
            return o.tolist()
        return str(o)

    data = (dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type)
            else cfg)
    data = cell_log.redact(data)
    return {"config": json.dumps(data, default=default, sort_keys=True)}


def foxglove_layout() -> str:
    """The Foxglove layout for a cell recording (docs/foxglove-layout.json is this, written by
    ``python -m cellctl.recorder layout``): images, 3-D scene, tactile and state plots, the
    state timeline, cycle summaries, commands and logs."""
    import foxglove.layouts as fl

    def item(content: Any, proportion: float = 1.0) -> Any:
        return fl.SplitItem(proportion=proportion, content=content)

    def plot(title: str, paths: list[str]) -> Any:
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=p) for p in paths], show_legend=True))

    depth = fl.ImagePanel(title="depth (mm)", config=fl.ImageConfig(
        image_mode=fl.ImageModeConfig(image_topic="/camera/depth",
                                      image_schema_name="foxglove.RawImage")))
    color = fl.ImagePanel(title="colour", config=fl.ImageConfig(
        image_mode=fl.ImageModeConfig(image_topic="/camera/color",
                                      image_schema_name="foxglove.CompressedImage")))
    scene = fl.ThreeDeePanel(title="cell (base frame, m)", config=fl.ThreeDeeConfig(
        fixed_frame="base", follow_tf="base", topics={
            "/scene": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
            "/gripper/predicted": fl.BaseRendererPoseTopicSettings(visible=True),
            "/gripper/actual": fl.BaseRendererPoseTopicSettings(visible=True)}))
    states = fl.StateTransitionsPanel(title="state", config=fl.StateTransitionsConfig(
        paths=[fl.StateTransitionsSeries(value="/cell/transition.target", label="state"),
               fl.StateTransitionsSeries(value="/cell/cycle.outcome", label="outcome")]))
    tactile = plot("significant pressure (counts)", [f"/hand/tactile.spt[{k}]"
                                                     for k in range(3)])
    flex = plot("finger flex (rad)", [f"/hand/tactile.flex[{k}]" for k in range(3)])
    state = plot("state: object size (mm)", ["/cell/state.h_a", "/cell/state.l_a",
                                             "/cell/state.w_a", "/cell/state.score"])
    action = plot("action: thresholds (counts)", ["/cell/action.spt_1", "/cell/action.spt_2",
                                                  "/cell/action.spt_3"])
    cycle = fl.RawMessagesPanel(title="cycle summary", config=fl.RawMessagesConfig(
        topic_path="/cell/cycle"))
    command = fl.RawMessagesPanel(title="operator commands", config=fl.RawMessagesConfig(
        topic_path="/ctl/command"))
    logs = fl.LogPanel(title="log", config=fl.LogConfig(topic_to_render="/log"))
    layout = fl.Layout(content=fl.SplitContainer(direction="column", items=[
        item(fl.SplitContainer(direction="row", items=[
            item(depth), item(color), item(scene, 1.5)]), 1.2),
        item(fl.SplitContainer(direction="row", items=[
            item(tactile), item(flex), item(state), item(action)])),
        item(states, 0.5),
        item(fl.SplitContainer(direction="row", items=[
            item(cycle), item(command), item(logs, 1.5)])),
    ]))
    return json.dumps(json.loads(layout.to_json()), indent=2) + "\n"


if __name__ == "__main__":
    import sys

    if sys.argv[1:] == ["layout"]:
        sys.stdout.write(foxglove_layout())
    else:
        sys.exit("usage: python -m cellctl.recorder layout > docs/foxglove-layout.json")
