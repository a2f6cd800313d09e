"""Kinect v2 through libfreenect2's Python binding, pylibfreenect2 (``[camera] backend =
"freenect2"``).

Opening follows libfreenect2: ``Freenect2().enumerateDevices()`` → ``openDevice(serial,
pipeline)`` with a depth pipeline chosen by name (CUDA / OpenGL / OpenCL / CPU) → a
``SyncMultiFrameListener`` for Color | Depth → ``startStreams`` → the first frame. What the
vendors' code does on failure decides the shape of this (see :mod:`drivers.kinect.selfcheck`):

- serials are ``bytes``: pylibfreenect2 hands them back as bytes and ``openDevice`` passes its
  argument to a C++ ``std::string`` parameter, which takes bytes only (a ``str`` raises
  TypeError; r9y9/pylibfreenect2 pylibfreenect2/libfreenect2.pyx, ``Freenect2.openDevice``);
- pipeline constructors never raise: OpenGL without a display ends the process with
  ``exit(-1)``, a GPU pipeline that fails to initialise constructs and then delivers no depth.
  So OpenGL is skipped when there is no display, and a pipeline counts as working only once a
  frame has arrived through it;
- a failed open returns a wrapper around NULL, never None, and ``startStreams`` reports
  nothing. So, with ``self_check`` on, the camera is first opened in a child process
  (``python -m drivers.kinect.selfcheck``), where a crash costs nothing and says which step
  failed; only a pipeline that delivered a frame there is opened here.

A capture drops frames already waiting (so the frame is taken after the call), waits for the next
with a deadline, and — with ``register`` — runs ``Registration.apply`` to undistort depth and map
colour onto it. Depth arrives as 512×424 float32 millimetres; it leaves as uint16 mm with every
invalid pixel (0, NaN, ±inf, out of uint16 range) set to 0, the convention every consumer of
DepthFrame uses.

pylibfreenect2 calls block (USB, GPU), so they run in a worker thread; pylibfreenect2 is imported
only when this backend is created.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import io
import json
import os
import signal
import sys
import warnings
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from cellctl.core import aio, log
from cellctl.core.config import build
from cellctl.core.errors import DeviceError, DeviceTimeout
from cellctl.core.fsutil import atomic_file
from drivers.base import REGISTRY, BackendContext, Camera
from drivers.kinect.config import KinectConfig
from drivers.kinect.selfcheck import PIPELINE_CLASSES
from drivers.messages import DepthFrame

WIDTH, HEIGHT = 512, 424  # Kinect v2 depth


def depth_to_uint16(depth_mm: Any) -> NDArray[np.uint16]:
    """float mm → uint16 mm; 0, NaN, ±inf, negative and > 65535 become 0 (invalid)."""
    d = np.asarray(depth_mm, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0) & (d <= 65535)
    return np.where(valid, np.rint(np.where(valid, d, 0)), 0).astype(np.uint16)


def load_reference(path: str | Path) -> NDArray[np.uint16]:
    """The empty-table reference image from an .npy (uint16 or float mm) or a 16-bit PNG."""
    p = Path(path)
    if not p.is_file():
        raise DeviceError(f"reference image {p} does not exist; capture one at commissioning "
                          "(KinectCamera.capture_reference) or fix [camera] reference_path",
                          device="camera", path=str(p), reason="no reference")
    suffix = p.suffix.lower()
    if suffix == ".npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise DeviceError(f"reference image {p} is not a readable .npy array ({err})",
                              device="camera", path=str(p), reason="bad reference") from err
    elif suffix == ".png":
        arr = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if arr is None or arr.dtype != np.uint16 or arr.ndim != 2:
            raise DeviceError(f"reference image {p} must be a single-channel 16-bit PNG of "
                              "depth in mm", device="camera", path=str(p), reason="bad reference")
    else:
        raise DeviceError(f"reference image {p} must be .npy or .png, not {suffix or 'no suffix'}",
                          device="camera", path=str(p), reason="bad reference")
    if arr.shape != (HEIGHT, WIDTH) or arr.dtype.kind not in "uif":
        raise DeviceError(f"reference image {p} has shape {arr.shape} {arr.dtype}; expected "
                          f"({HEIGHT}, {WIDTH}) depth in mm", device="camera", path=str(p),
                          reason="bad reference")
    return depth_to_uint16(arr)


def save_reference(depth: NDArray[np.uint16], path: str | Path) -> Path:
    """Write a reference image atomically (temp file + os.replace): .npy or 16-bit .png."""
    p = Path(path)
    if depth.shape != (HEIGHT, WIDTH) or depth.dtype != np.uint16:
        raise ValueError(f"reference must be ({HEIGHT}, {WIDTH}) uint16 mm, got "
                         f"{depth.shape} {depth.dtype}")
    suffix = p.suffix.lower()
    if suffix == ".npy":
        buf = io.BytesIO()
        np.save(buf, depth, allow_pickle=False)
        data = buf.getvalue()
    elif suffix == ".png":
        ok, enc = cv2.imencode(".png", depth)
        if not ok:
            raise ValueError("PNG encoding failed")
        data = enc.tobytes()
    else:
        raise ValueError(f"reference path must end in .npy or .png, got {p.name}")
    p.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(p, "wb") as f:
        f.write(data)
    return p


class KinectCamera(Camera):
    def __init__(self, cfg: KinectConfig, ctx: BackendContext) -> None:
        self.cfg = cfg
        self.clock = ctx.clock
        try:
            self.f2 = importlib.import_module("pylibfreenect2")
        except ImportError as err:
            raise DeviceError(
                f"the Kinect v2 backend needs libfreenect2 and its Python binding pylibfreenect2 "
                f"({err}); install libfreenect2, then `pip install pylibfreenect2` with "
                "LIBFREENECT2_INSTALL_PREFIX set, or choose another camera backend",
                device="camera", reason="freenect2 missing") from err
        self._fn: Any = None
        self._dev: Any = None
        self._listener: Any = None
        self._reg: Any = None
        self._undistorted: Any = None
        self._registered: Any = None
        self.pipeline_name = ""
        self.serial = ""
        self._seq = 0
        self._last_frame_seq = -1
        self._reference: DepthFrame | None = None
        self._lock = asyncio.Lock()
        self.skipped: dict[str, str] = {}  # pipelines left out at start, and why
        self._log = log.get("drivers.kinect.camera")

    # ------------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        if self._dev is not None:
            return
        serial = await asyncio.to_thread(self._find_serial)
        candidates, skipped = self._candidates()
        if self.cfg.self_check and candidates:
            candidates = await self._self_check(serial, candidates, skipped)
        await asyncio.to_thread(self._open, serial, candidates, skipped)

    def _find_serial(self) -> bytes:
        fn = self.f2.Freenect2()
        n = int(fn.enumerateDevices())
        if n == 0:
            raise DeviceError("no Kinect v2 found; check it is on a USB 3 port, powered, and "
                              "that the udev rules of libfreenect2 are installed",
                              device="camera", reason="no device")
        serials = [_as_bytes(fn.getDeviceSerialNumber(i)) for i in range(n)]
        serial = self.cfg.serial.encode("ascii") if self.cfg.serial else serials[0]
        if serial not in serials:
            raise DeviceError(f"Kinect v2 with serial {serial.decode()!r} not found; connected: "
                              f"{[s.decode(errors='replace') for s in serials]} — fix [camera] "
                              "serial", device="camera", reason="no device",
                              serial=serial.decode())
        self._fn = fn
        return serial

    def _candidates(self) -> tuple[list[str], dict[str, str]]:
        """Pipelines worth trying, in order, and why the others are left out."""
        usable: list[str] = []
        skipped: dict[str, str] = {}
        for name in dict.fromkeys((self.cfg.pipeline, *self.cfg.fallback)):
            if getattr(self.f2, PIPELINE_CLASSES[name], None) is None:
                skipped[name] = "not compiled into this libfreenect2 build"
            elif name == "opengl" and not have_display():
                # libfreenect2 (src/opengl_depth_packet_processor.cpp) calls exit(-1) when
                # glfwInit or the hidden window fails: never construct it without a display
                skipped[name] = ("no display ($DISPLAY and $WAYLAND_DISPLAY are unset), and "
                                 "libfreenect2's OpenGL set-up ends the process without one")
            else:
                usable.append(name)
        return usable, skipped

    async def _self_check(self, serial: bytes, candidates: list[str],
                          skipped: dict[str, str]) -> list[str]:
        """Open the camera in a child process with each candidate until one delivers a frame;
        return that one and those after it. A child that dies says where through its stages."""
        for i, name in enumerate(candidates):
            stage, result, rc, err = await self._run_check(serial, name)
            if result is not None and result.get("ok"):
                self._log.info("camera_self_check_passed", pipeline=name)
                return candidates[i:]
            why = self._check_failure(serial, name, stage, result, rc, err)
            skipped[name] = why
            self._log.warning("camera_pipeline_unusable", pipeline=name, reason=why)
        raise self._no_pipeline(skipped)

    async def _run_check(self, serial: bytes, name: str
                         ) -> tuple[str, dict[str, Any] | None, int | None, str]:
        timeout = self.cfg.self_check_timeout
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "drivers.kinect.selfcheck", "--serial", serial.decode(),
            "--pipeline", name, "--timeout-ms", str(int(self.cfg.start_timeout * 1000)),
            stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE)
        try:
            out, errb = await aio.wait_for(proc.communicate(), timeout)
        except TimeoutError as exc:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            out, errb = await proc.communicate()
            stage = _last_stage(out)
            raise DeviceTimeout(
                f"the Kinect v2 self-check with the {name} pipeline did not finish within "
                f"{timeout:.0f} s (stuck at {stage!r}); check the USB 3 link and that no other "
                "process holds the camera", device="camera", reason="self-check timeout",
                pipeline=name, stage=stage) from exc
        result = None
        for line in out.decode(errors="replace").splitlines():
            with contextlib.suppress(ValueError):
                msg = json.loads(line)
                if isinstance(msg, dict) and "ok" in msg:
                    result = msg
        return _last_stage(out), result, proc.returncode, errb.decode(errors="replace")[-400:]

    def _check_failure(self, serial: bytes, name: str, stage: str,
                       result: dict[str, Any] | None, rc: int | None, err: str) -> str:
        """Why the child failed with pipeline ``name``; raises when no other pipeline can help
        (the device itself did not open or start)."""
        sn = serial.decode()
        if result is not None:
            reason = result.get("reason", "")
            if reason == "no frames":
                return (f"delivered no frame within {self.cfg.start_timeout} s (a GPU pipeline "
                        "that failed to initialise delivers no depth)")
            if reason == "not compiled in":
                return "not compiled into this libfreenect2 build"
            if reason == "no device":
                raise DeviceError(f"Kinect v2 {sn} disappeared during the self-check; check its "
                                  "USB 3 cable and power", device="camera", reason="no device",
                                  serial=sn)
            if stage == "pipeline":
                return f"could not be created ({result.get('error', reason)})"
            raise DeviceError(f"Kinect v2 {sn} failed its self-check at {stage!r}: "
                              f"{result.get('error', reason)}", device="camera",
                              reason="open failed" if stage == "open" else "start failed",
                              serial=sn, stage=stage)
        how = _describe_exit(rc)
        if stage == "pipeline":
            return (f"creating it ended the check process ({how}); libfreenect2 calls exit(-1) "
                    "when it cannot create an OpenGL context")
        if stage == "open":
            raise DeviceError(
                f"opening Kinect v2 {sn} failed: libfreenect2 returned no device and the check "
                f"process crashed on it ({how}). The camera is busy in another process, its USB "
                "device is not accessible to this user (install libfreenect2's udev rules), or "
                "the USB 3 link failed", device="camera", reason="open failed", serial=sn)
        if stage in ("start", "frame", "close"):
            raise DeviceError(f"Kinect v2 {sn} opened but the check process died at {stage!r} "
                              f"({how}); check the USB 3 controller and libfreenect2's log: "
                              f"{err.strip()[-200:]}", device="camera", reason="start failed",
                              serial=sn, stage=stage)
        raise DeviceError(f"the Kinect v2 self-check could not run ({how} at {stage!r}): "
                          f"{err.strip()[-300:]}; run `python -m drivers.kinect.selfcheck "
                          f"--serial {sn} --pipeline cpu` by hand to see why", device="camera",
                          reason="self-check failed", stage=stage)

    def _open(self, serial: bytes, candidates: list[str], skipped: dict[str, str]) -> None:
        f2, fn, sn = self.f2, self._fn, serial.decode()
        timeout_ms = int(self.cfg.start_timeout * 1000)
        for name in candidates:
            pipeline = getattr(f2, PIPELINE_CLASSES[name])()
            # no None check is possible: a failed open is a wrapper around NULL (self_check
            # opened the device a moment ago in a child process, where a crash is harmless)
            dev = fn.openDevice(serial, pipeline=pipeline)
            try:
                listener = f2.SyncMultiFrameListener(f2.FrameType.Color | f2.FrameType.Depth)
                dev.setColorFrameListener(listener)
                dev.setIrAndDepthFrameListener(listener)
                dev.startStreams(rgb=True, depth=True)  # returns nothing, even on failure
                first = listener.waitForNewFrame(milliseconds=timeout_ms)
                if first is None:
                    skipped[name] = (f"delivered no frame within {self.cfg.start_timeout} s "
                                     "after startStreams")
                    self._log.warning("camera_pipeline_unusable", pipeline=name,
                                      reason=skipped[name])
                    _shut(dev)
                    continue
                listener.release(first)
                if self.cfg.register:
                    self._reg = f2.Registration(dev.getIrCameraParams(),
                                                dev.getColorCameraParams())
                    self._undistorted = f2.Frame(WIDTH, HEIGHT, 4)
                    self._registered = f2.Frame(WIDTH, HEIGHT, 4)
            except Exception as err:
                _shut(dev)
                raise DeviceError(f"Kinect v2 {sn} failed to start streaming ({err})",
                                  device="camera", reason="start failed", serial=sn) from err
            self._dev, self._listener, self.serial, self.pipeline_name = dev, listener, sn, name
            self.skipped = dict(skipped)
            return
        raise self._no_pipeline(skipped)

    def _no_pipeline(self, skipped: dict[str, str]) -> DeviceError:
        why = "; ".join(f"{n}: {r}" for n, r in skipped.items()) or "none configured"
        return DeviceError(f"no libfreenect2 depth pipeline works here ({why}); add 'cpu' to "
                           "[camera] fallback", device="camera", reason="no pipeline",
                           skipped=dict(skipped))

    async def close(self) -> None:
        dev, self._dev = self._dev, None
        if dev is not None:
            def down() -> None:
                with contextlib.suppress(Exception):
                    dev.stop()
                with contextlib.suppress(Exception):
                    dev.close()

            await asyncio.to_thread(down)
        self._listener = self._reg = None

    # ------------------------------------------------------------------ frames

    async def capture(self, color: bool = True) -> DepthFrame:
        if self._dev is None:
            raise DeviceError("camera not started; call start() first", device="camera",
                              reason="not started")
        async with self._lock:
            depth, bgr, _frame_seq = await asyncio.to_thread(self._grab, color)
            stamp = self.clock.now()
        self._seq += 1
        frame = DepthFrame(stamp=stamp, seq=self._seq, depth=depth)
        if color and bgr is not None:
            ok, enc = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality])
            if not ok:
                raise DeviceError("JPEG encoding of the colour image failed", device="camera")
            frame.color_jpeg = enc.reshape(-1).astype(np.uint8)
            frame.color_height, frame.color_width = bgr.shape[:2]
        frame.validate()
        return frame

    def _grab(self, color: bool) -> tuple[NDArray[np.uint16], NDArray[np.uint8] | None, int]:
        lst = self._listener
        # Frames already queued were taken before the call: drop them.
        while lst.hasNewFrame():
            lst.release(lst.waitForNewFrame())
        timeout_ms = int(self.cfg.frame_timeout * 1000)
        frames = lst.waitForNewFrame(milliseconds=timeout_ms)
        if frames is None:
            raise DeviceTimeout(f"no frame from the Kinect v2 within {self.cfg.frame_timeout} s; "
                                "check the USB 3 link (bandwidth, cable) and that no other "
                                "process holds the device", device="camera", reason="timeout")
        try:
            depth_f = frames["depth"]
            color_f = frames["color"]
            seq = int(depth_f.sequence)
            if seq <= self._last_frame_seq:
                raise DeviceError(f"Kinect v2 delivered an old frame (sequence {seq} after "
                                  f"{self._last_frame_seq})", device="camera", reason="stale")
            self._last_frame_seq = seq
            bgr = None
            if self.cfg.register:
                self._reg.apply(color_f, depth_f, self._undistorted, self._registered)
                depth = depth_to_uint16(self._undistorted.asarray(np.float32))
                if color and self.cfg.color == "registered":
                    bgr = np.ascontiguousarray(self._registered.asarray(np.uint8)[:, :, :3])
            else:
                depth = depth_to_uint16(depth_f.asarray(np.float32))
            if color and bgr is None:
                bgr = np.ascontiguousarray(color_f.asarray(np.uint8)[:, :, :3])  # BGRX → BGR
        except DeviceError:
            raise
        except Exception as err:
            raise DeviceError(f"Kinect v2 frame could not be read ({err})", device="camera",
                              reason="bad frame") from err
        finally:
            lst.release(frames)  # the arrays above are copies; the frame memory goes back
        if depth.shape != (HEIGHT, WIDTH):
            raise DeviceError(f"depth frame is {depth.shape}, expected ({HEIGHT}, {WIDTH})",
                              device="camera", reason="bad frame")
        return depth, bgr, seq

    async def reference(self) -> DepthFrame:
        if self._reference is None:
            if not self.cfg.reference_path:
                raise DeviceError("no reference image configured; set [camera] reference_path "
                                  "to an .npy or 16-bit PNG of the empty table (capture one at "
                                  "commissioning with capture_reference)", device="camera",
                                  reason="no reference")
            depth = await asyncio.to_thread(load_reference, self.cfg.reference_path)
            self._reference = DepthFrame(stamp=self.clock.now(), seq=0, depth=depth,
                                         reference=True)
        r = self._reference
        return DepthFrame(stamp=r.stamp, seq=r.seq, depth=r.depth.copy(), reference=True)

    async def capture_reference(self, frames: int = 9, path: str | None = None) -> DepthFrame:
        """Commissioning: the per-pixel median of ``frames`` captures of the empty table (valid
        samples only, so holes fill in and noise drops); saved atomically to ``path`` (or the
        configured reference_path) and used as the reference from now on."""
        if frames < 1:
            raise ValueError("frames must be >= 1")
        stack = np.stack([(await self.capture(color=False)).depth for _ in range(frames)])
        masked = np.where(stack > 0, stack.astype(np.float64), np.nan)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN pixels stay invalid (NaN)
            med = np.nanmedian(masked, axis=0)
        depth = depth_to_uint16(med)
        target = path or self.cfg.reference_path
        if target:
            await asyncio.to_thread(save_reference, depth, target)
        self._reference = DepthFrame(stamp=self.clock.now(), seq=0, depth=depth, reference=True)
        return await self.reference()


def have_display() -> bool:
    """Whether GLFW can reach a display server (X11 or Wayland) from this process."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _as_bytes(s: Any) -> bytes:
    # pylibfreenect2 returns std::string as bytes; accept str from other builds of it
    return s if isinstance(s, bytes) else str(s).encode("ascii")


def _shut(dev: Any) -> None:
    with contextlib.suppress(Exception):
        dev.stop()
    with contextlib.suppress(Exception):
        dev.close()


def _last_stage(out: bytes) -> str:
    stage = "spawn"
    for line in out.decode(errors="replace").splitlines():
        with contextlib.suppress(ValueError):
            msg = json.loads(line)
            if isinstance(msg, dict) and "stage" in msg:
                stage = str(msg["stage"])
    return stage


def _describe_exit(rc: int | None) -> str:
    if rc is None:
        return "no exit status"
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    if rc == 255:
        return "exit status 255, i.e. exit(-1)"
    return f"exit status {rc}"


@REGISTRY.register("camera", "freenect2")
def make_freenect2_camera(options: dict[str, Any], ctx: BackendContext) -> KinectCamera:
    return KinectCamera(build(KinectConfig, options, "camera"), ctx)
