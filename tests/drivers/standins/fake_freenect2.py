"""A fake ``pylibfreenect2`` module with a fake Kinect v2, injected through ``sys.modules``.

The API surface is pylibfreenect2's (Freenect2, Freenect2Device, SyncMultiFrameListener with
``waitForNewFrame(milliseconds=…)`` returning None on timeout, FrameMap keyed by "color"/"depth",
Frame.asarray, Registration.apply with its shape checks, packet pipeline classes that exist only
when "compiled in"). The device streams from a thread at 30 frames/s: depth is a table plane
~1100 mm away with a box on it, float32 mm, with invalid pixels as 0, NaN and +inf; colour is
1920×1080 BGRX.
"""

from __future__ import annotations

import enum
import sys
import threading
import time
import types
from dataclasses import dataclass, field
from typing import Any

import numpy as np

W, H = 512, 424
CW, CH = 1920, 1080


class FrameType(enum.IntEnum):
    Color = 1
    Ir = 2
    Depth = 4


class Frame:
    def __init__(self, width: int | None = None, height: int | None = None,
                 bytes_per_pixel: int | None = None, frame_type: int = -1,
                 data: np.ndarray | None = None, sequence: int = 0) -> None:
        self.width = width or 0
        self.height = height or 0
        self.bytes_per_pixel = bytes_per_pixel or 0
        self.frame_type = frame_type
        self.sequence = sequence
        self.timestamp = sequence * 266  # libfreenect2 counts 0.125 ms ticks
        self.take_ownership = data is None
        self._data = data if data is not None else np.zeros(
            (self.height, self.width, self.bytes_per_pixel), np.uint8)
        self.released = False

    def asarray(self, dtype: Any = None) -> np.ndarray:
        if self.released:
            raise RuntimeError("frame used after release")
        if dtype is None:
            dtype = np.uint8 if self.frame_type == FrameType.Color else np.float32
        if dtype == np.float32:
            if self._data.dtype == np.float32:
                return self._data
            return self._data.reshape(self.height, self.width * 4).view(np.float32)
        if self._data.dtype == np.uint8:
            return self._data
        return self._data.view(np.uint8).reshape(self.height, self.width, 4)


class FrameMap:
    def __init__(self, frames: dict[int, Frame]) -> None:
        self._frames = frames

    def __getitem__(self, key: Any) -> Frame:
        if isinstance(key, str):
            key = {"color": FrameType.Color, "ir": FrameType.Ir, "depth": FrameType.Depth}[key]
        return self._frames[int(key)]


class SyncMultiFrameListener:
    def __init__(self, frame_types: int = 7) -> None:
        self.frame_types = frame_types
        self._cond = threading.Condition()
        self._pending: FrameMap | None = None
        self.outstanding = 0  # frame maps handed out and not released

    def _deliver(self, fm: FrameMap) -> None:
        with self._cond:
            self._pending = fm  # libfreenect2 keeps only the newest
            self._cond.notify_all()

    def hasNewFrame(self) -> bool:
        with self._cond:
            return self._pending is not None

    def waitForNewFrame(self, frame_map: Any = None, milliseconds: int = -1) -> FrameMap | None:
        with self._cond:
            ok = self._cond.wait_for(lambda: self._pending is not None,
                                     None if milliseconds < 0 else milliseconds / 1000)
            if not ok:
                return None
            fm, self._pending = self._pending, None
            self.outstanding += 1
            return fm

    def release(self, frame_map: FrameMap) -> None:
        with self._cond:
            self.outstanding -= 1
        for f in frame_map._frames.values():
            f.released = True


class Registration:
    def __init__(self, irparams: Any, cparams: Any) -> None:
        self.applied = 0

    def apply(self, rgb: Frame, depth: Frame, undistorted: Frame, registered: Frame,
              enable_filter: bool = True, bigdepth: Any = None,
              color_depth_map: Any = None) -> None:
        if (rgb.width, rgb.height) != (CW, CH):
            raise ValueError(f"Shape of color frame {rgb.width}x{rgb.height} is invalid.")
        if (depth.width, depth.height) != (W, H):
            raise ValueError("Shape of depth frame is invalid. Expected 512x424.")
        for fr in (undistorted, registered):
            if (fr.width, fr.height) != (W, H) or not fr.take_ownership:
                raise ValueError("undistorted/registered must be owned 512x424 frames")
        d = depth.asarray(np.float32)
        undistorted._data = d.copy()  # the fake lens has no distortion
        small = rgb.asarray(np.uint8)[::CH // H + 1, ::CW // W][:H, :W]
        reg = np.zeros((H, W, 4), np.uint8)
        reg[: small.shape[0], : small.shape[1]] = small
        reg[~(np.isfinite(d) & (d > 0))] = 0  # no colour where depth is invalid
        registered._data = reg
        self.applied += 1


class PacketPipeline:
    pass


class CpuPacketPipeline(PacketPipeline):
    pass


@dataclass
class FakeKinect:
    """The device(s) on the fake USB bus and how they misbehave."""

    serials: list[str] = field(default_factory=lambda: ["012345678912"])
    pipelines: tuple[str, ...] = ("CpuPacketPipeline", "OpenGLPacketPipeline")
    broken_pipelines: tuple[str, ...] = ()  # present but failing to initialise (no GPU)
    fps: float = 30.0
    streaming: bool = True  # False: the device stops delivering frames
    open_fails: bool = False
    opened: list[tuple[str, str]] = field(default_factory=list)  # (serial, pipeline class)
    table_mm: float = 1100.0

    def __post_init__(self) -> None:
        self.sequence = 0
        self.devices: list[Device] = []

    def depth(self, seq: int) -> np.ndarray:
        rng = np.random.default_rng(seq)
        d = np.full((H, W), self.table_mm, np.float32) + rng.normal(0, 1.5, (H, W)).astype(
            np.float32)
        d[180:240, 200:320] -= 100.0  # a box 100 mm tall
        d[0:4, :] = 0.0  # out of range along the top edge
        d[100, 100:110] = np.nan
        d[300, 50:55] = np.inf
        d[301, 50:55] = -np.inf
        d[10, 10] = 70000.0  # beyond uint16
        return d

    def color(self, seq: int) -> np.ndarray:
        c = np.zeros((CH, CW, 4), np.uint8)
        c[:, :, 1] = 120
        c[400:700, 800:1200, 2] = 200
        return c


class Device:
    def __init__(self, kinect: FakeKinect, serial: str) -> None:
        self.kinect, self.serial = kinect, serial
        self.listeners: list[SyncMultiFrameListener] = []
        self._running = False
        self._thread: threading.Thread | None = None
        self.closed = False

    def getSerialNumber(self) -> str:
        return self.serial

    def getIrCameraParams(self) -> object:
        return object()

    def getColorCameraParams(self) -> object:
        return object()

    def setColorFrameListener(self, listener: SyncMultiFrameListener) -> None:
        self.listeners.append(listener)

    def setIrAndDepthFrameListener(self, listener: SyncMultiFrameListener) -> None:
        if listener not in self.listeners:
            self.listeners.append(listener)

    def start(self) -> None:
        self.startStreams(True, True)

    def startStreams(self, rgb: bool, depth: bool) -> None:
        self._running = True

        def run() -> None:
            k = self.kinect
            while self._running:
                time.sleep(1.0 / k.fps)
                if not k.streaming:
                    continue
                k.sequence += 1
                s = k.sequence
                fm = FrameMap({
                    FrameType.Depth: Frame(W, H, 4, FrameType.Depth, k.depth(s), s),
                    FrameType.Color: Frame(CW, CH, 4, FrameType.Color, k.color(s), s),
                })
                for lst in self.listeners:
                    lst._deliver(fm)

        self._thread = threading.Thread(target=run, name="fake-kinect", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(2)

    def close(self) -> None:
        self.stop()
        self.closed = True


def make_module(kinect: FakeKinect) -> types.ModuleType:
    mod = types.ModuleType("pylibfreenect2")

    class Freenect2:
        def enumerateDevices(self) -> int:
            return len(kinect.serials)

        def getDeviceSerialNumber(self, idx: int) -> bytes:
            return kinect.serials[idx].encode()  # Cython hands std::string back as bytes

        def openDevice(self, name: Any, pipeline: Any = None) -> Device | None:
            if kinect.open_fails:
                return None
            serial = name.decode() if isinstance(name, bytes) else str(name)
            kinect.opened.append((serial, type(pipeline).__name__))
            dev = Device(kinect, serial)
            kinect.devices.append(dev)
            return dev

    def pipeline_class(name: str) -> type:
        broken = name in kinect.broken_pipelines

        def init(self: Any) -> None:
            if broken:
                raise RuntimeError(f"{name}: failed to initialise (no GPU context)")

        return type(name, (PacketPipeline,), {"__init__": init})

    mod.Freenect2 = Freenect2  # type: ignore[attr-defined]
    mod.FrameType = FrameType  # type: ignore[attr-defined]
    mod.Frame = Frame  # type: ignore[attr-defined]
    mod.SyncMultiFrameListener = SyncMultiFrameListener  # type: ignore[attr-defined]
    mod.Registration = Registration  # type: ignore[attr-defined]

    def module_getattr(name: str) -> type:
        # pipelines are looked up when used, so a test can change what is "compiled in"
        if name.endswith("PacketPipeline") and name in kinect.pipelines:
            return pipeline_class(name)
        raise AttributeError(name)

    setattr(mod, "__getattr__", module_getattr)  # noqa: B010 - PEP 562 module hook
    return mod


def install(monkeypatch: Any, kinect: FakeKinect) -> None:
    monkeypatch.setitem(sys.modules, "pylibfreenect2", make_module(kinect))
