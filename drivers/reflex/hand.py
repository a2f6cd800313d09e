"""ReFlex TakkTile hand through its ROS driver (``[hand] backend = "ros"``), for the Pi bridge.

Two nodes of RightHand Robotics' reflex-ros-pkg stand between this backend and the hand, and
what they do decides how it talks to them:

- the driver, ``reflex_driver_node`` (reflex_driver/src/reflex_driver_node.cpp), publishes
  ``<prefix>/hand_state`` (reflex_msgs/Hand: ``finger[3]`` with ``proximal``, ``pressure[9]``,
  ``contact[9]``; ``motor[4]`` with ``joint_angle``…) from the firmware's 25 ms packets, in ONE
  single-threaded loop (``ros::spinOnce(); rh.listen(0.001)``). Its ``/set_speed`` service
  sleeps 20 + 35 + 35 ms in that loop, so every speed change pauses ``hand_state`` ~90 ms and
  the packets queued meanwhile come out in a burst. ``pressure`` is ``raw - offset`` and
  ``contact`` is ``pressure > threshold`` with the thresholds of ``/set_tactile_threshold``;
- the hand node, ``reflex_takktile_hand.py`` (reflex/src/reflex/), takes the commands. Each
  subscribed topic has its own callback thread, every callback sleeps 50 ms
  (``disable_force_control``; 120 ms more while its tactile stops are on), and a 30 Hz loop
  sends the motors first the speeds (the blocking ``/set_speed`` call) and then the positions.
  A velocity means "go to max travel (v > 0) or to 0 (v <= 0) at |v|", preshape included
  (reflex_takktile_motor.py ``set_motor_velocity``): a zero velocity opens the hand.

So this backend sends every command as ONE ``<prefix>/command`` message (reflex_msgs/Command:
a pose and the speeds): one topic, one callback thread, so commands can never overtake each
other; the preshape always carries its own target, never 0; a stop is the current joint angles
at the speeds already set, so it needs no ``/set_speed`` stall; only a real speed change pays
for one. Even so a command lands 50–130 ms after it is published (the bridge's lookahead has to
cover that; the stand-in in tests/drivers/standins/fake_rospy.py reproduces the timing).

``contact`` is computed here from ``pressure`` with this backend's own threshold (the driver's
rule and its default of 20), so a firmware stop level set with ``/set_tactile_threshold`` does
not change what the bridge calls contact. Raw pressure is the firmware's byte-wide reading
remapped to 56..310 (firmware/reflex-takktile/tactile.c: ``510 - (p[0] < 200 ? p[0] + 255 :
p[0])``); past 310 it wraps to 56. So each sensor can show at most ``310 - offset`` counts above
its zero, and past that its reading jumps down by 255: a sensor at the top of its own range or
wrapped past it is reported at ``TACTILE_SATURATION`` (cellctl.core.limits), which the bridge
treats as the ceiling.

rospy is imported only when this backend is created. ``rospy.init_node`` blocks until the
master answers and raises nothing while it waits, so the master is asked first (XML-RPC
``getPid``, with a timeout) and ``init_node`` runs in a worker thread with a deadline; the
asyncio loop never blocks. Subscriber callbacks run on rospy's threads: they only stamp the
message and hand it to the loop with ``call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import os
import xmlrpc.client
from collections import deque
from typing import Any

import numpy as np

from cellctl.core import aio, log
from cellctl.core.config import build
from cellctl.core.errors import DeviceError, DeviceTimeout
from cellctl.core.limits import TACTILE_SATURATION
from drivers.base import REGISTRY, BackendContext, Hand
from drivers.messages import N_FINGERS, N_SENSORS, TactileSample
from drivers.reflex.config import ReflexRosConfig

RAW_MIN, RAW_MAX = 56, 310  # the firmware's remapped byte: 510 - (p0 < 200 ? p0 + 255 : p0)
RAW_SPAN = RAW_MAX - RAW_MIN + 1  # 255: the jump of a reading that wraps past the top
# reflex/yaml/reflex_takktile.yaml default_motor_speed (f1..f3, preshape), rad/s: what the hand
# node resets the speeds to; read from the parameter server when it has them
DEFAULT_SPEEDS = (3.0, 3.0, 3.0, 2.0)
MOTOR_PARAMS = ("_f1", "_f2", "_f3", "_preshape")


def _import_ros() -> tuple[Any, Any, Any, Any]:
    try:
        rospy = importlib.import_module("rospy")
        msg = importlib.import_module("reflex_msgs.msg")
        srv = importlib.import_module("reflex_msgs.srv")
        std = importlib.import_module("std_srvs.srv")
    except ImportError as err:
        raise DeviceError(
            f"the ReFlex ROS backend needs ROS 1 (rospy) and the reflex_msgs / std_srvs packages "
            f"({err}); source the ROS setup (e.g. /opt/ros/noetic/setup.bash) and the "
            "reflex-ros-pkg workspace before starting the hand, or choose another backend",
            device="hand", reason="ros missing") from err
    return rospy, msg, srv, std


class _TimeoutTransport(xmlrpc.client.Transport):
    def __init__(self, timeout: float) -> None:
        super().__init__()
        self._timeout = timeout

    def make_connection(self, host: Any) -> Any:
        conn = super().make_connection(host)
        conn.timeout = self._timeout
        return conn


def ros_master_pid(uri: str, timeout: float) -> int:
    """The master's pid through the ROS Master API (``getPid(caller_id)`` →
    ``[code, statusMessage, pid]``, ros/ros_comm tools/rosmaster/src/rosmaster/master_api.py),
    with a socket timeout: rosgraph's own check has none."""
    proxy = xmlrpc.client.ServerProxy(uri, transport=_TimeoutTransport(timeout))
    reply: Any = proxy.getPid("/cellctl_hand_check")
    code, status, pid = reply
    if code != 1:
        raise OSError(f"master answered code {code}: {status!r}")
    return int(pid)


class SensorRange:
    """Per-sensor top of range and wrap tracking (see the module doc)."""

    def __init__(self) -> None:
        self.headroom: np.ndarray | None = None  # (3, 9) counts above zero a sensor can show
        self.reset()

    def reset(self) -> None:
        self._last: np.ndarray | None = None
        self._wraps = np.zeros((N_FINGERS, N_SENSORS), np.int64)

    def set_offsets(self, offsets: np.ndarray) -> None:
        self.headroom = RAW_MAX - np.asarray(offsets, np.float64)
        self.reset()

    def saturated(self, p: np.ndarray) -> np.ndarray:
        """Which sensors are at or past the top of their range in this reading."""
        last = self._last
        if last is not None:
            d = p - last
            self._wraps += (d < -RAW_SPAN / 2).astype(np.int64)  # jumped down: wrapped past top
            self._wraps -= (d > RAW_SPAN / 2).astype(np.int64)  # jumped up: back below the top
            np.maximum(self._wraps, 0, out=self._wraps)
        self._last = p.copy()
        sat = self._wraps > 0
        if self.headroom is not None:
            sat |= (p + RAW_SPAN * self._wraps) >= self.headroom
        return sat


class ReflexHand(Hand):
    def __init__(self, cfg: ReflexRosConfig, ctx: BackendContext) -> None:
        self.cfg = cfg
        self.clock = ctx.clock
        self.rospy, self.msg, self.srv, self.std = _import_ros()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._queue: deque[tuple[float, Any]] = deque(maxlen=cfg.queue_size)
        self._arrived: asyncio.Event | None = None
        self._seq = 0
        self.dropped = 0  # samples overwritten because read() fell behind
        self._last: Any = None  # last hand_state message (a stop holds where it is)
        self._closing = False
        self._sub: Any = None
        self._cmd_pub: Any = None
        self._started = False
        self._speeds = list(DEFAULT_SPEEDS)  # what the hand node's motors are set to, rad/s
        self._defaults = list(DEFAULT_SPEEDS)
        self._preshape_target: float | None = None  # the preshape the hand node holds
        self.range = SensorRange()
        self.offsets: np.ndarray | None = None  # the driver's tactile zero per sensor, raw
        self.commands: list[Any] = []  # every Command published (for the log and the tests)
        self._log = log.get("drivers.reflex.hand")

    def _name(self, leaf: str) -> str:
        return f"{self.cfg.topic_prefix}/{leaf}"

    # ------------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        if self._started:
            return
        self._loop = asyncio.get_running_loop()
        self._arrived = asyncio.Event()
        rospy, msg = self.rospy, self.msg
        if self.cfg.init_node:
            await self._check_master()
            await self._init_node()
        self._cmd_pub = rospy.Publisher(self._name("command"), msg.Command, queue_size=10)
        self._sub = rospy.Subscriber(self._name("hand_state"), msg.Hand, self._on_state,
                                     queue_size=1)
        self._started = True
        try:
            # both vendor nodes must be up: commands go to the hand node, samples come from
            # the driver, and a missing node would otherwise only show as silence
            await self._wait_service("calibrate_tactile", "the reflex_takktile driver")
            await self._wait_service("enable_tactile_stops", "the reflex_takktile_hand node")
            first = await self.read()
            self._read_params(first)
            if self.cfg.calibrate_tactile_on_start:
                await self.calibrate_tactile()
            if self.cfg.firmware_ceiling:
                await self.set_firmware_stop(self.cfg.firmware_ceiling)
        except BaseException:
            await self.close()
            raise

    async def _check_master(self) -> None:
        uri = os.environ.get("ROS_MASTER_URI", "http://localhost:11311")
        t = self.cfg.master_timeout
        try:
            await aio.wait_for(asyncio.to_thread(ros_master_pid, uri, t), t + 1.0)
        except (OSError, TimeoutError, xmlrpc.client.Error, ValueError) as err:
            raise DeviceError(
                f"no ROS master answers at ROS_MASTER_URI={uri} ({err or 'timeout'}); start "
                "roscore and the hand (roslaunch reflex reflex_takktile.launch) or fix "
                "ROS_MASTER_URI", device="hand", reason="no ros master", uri=uri) from err

    async def _init_node(self) -> None:
        rospy = self.rospy

        def init() -> None:
            # disable_signals: rospy installs signal handlers only from the main thread
            # (ros/ros_comm clients/rospy/src/rospy/client.py init_node)
            rospy.init_node(self.cfg.node_name, anonymous=True, disable_signals=True)

        try:
            await aio.wait_for(asyncio.to_thread(init), self.cfg.init_timeout)
        except TimeoutError as err:
            raise DeviceTimeout(
                f"rospy.init_node did not register with the ROS master within "
                f"{self.cfg.init_timeout} s (it waits forever and raises nothing); check "
                "ROS_MASTER_URI and ROS_IP/ROS_HOSTNAME on the Pi", device="hand",
                reason="ros init") from err
        except rospy.ROSException as err:
            raise DeviceError(f"cannot start the ROS node {self.cfg.node_name!r} ({err}); is "
                              "roscore running and ROS_MASTER_URI set?", device="hand",
                              reason="ros init") from err

    async def _wait_service(self, leaf: str, what: str) -> None:
        name = self._name(leaf)
        rospy = self.rospy

        def wait() -> None:
            rospy.wait_for_service(name, timeout=self.cfg.service_timeout)

        try:
            await aio.wait_for(asyncio.to_thread(wait), self.cfg.service_timeout * 2)
        except (TimeoutError, rospy.ROSException) as err:
            raise DeviceTimeout(f"{what} is not running ({name} not advertised within "
                                f"{self.cfg.service_timeout} s); start the hand with roslaunch "
                                "reflex reflex_takktile.launch", device="hand", service=name,
                                reason="no service") from err

    def _read_params(self, first: Any) -> None:
        """Default speeds and tactile offsets from the parameter server (the launch files load
        reflex/yaml/reflex_takktile.yaml and reflex_driver/yaml/tactile_calibrate.yaml)."""
        get = self.rospy.get_param
        base = self.cfg.topic_prefix
        for i, suffix in enumerate(MOTOR_PARAMS):
            with contextlib.suppress(Exception):
                v = float(get(f"{base}{suffix}/default_motor_speed", DEFAULT_SPEEDS[i]))
                if np.isfinite(v) and v > 0:
                    self._defaults[i] = v
        self._speeds = list(self._defaults)  # the hand node starts at its defaults
        try:
            off = np.array([get(f"/tactile_offset_f{k + 1}") for k in range(N_FINGERS)],
                           np.float64)
        except Exception:  # not loaded: the wrap tracking still works, the top is unknown
            off = None
        if off is not None and off.shape == (N_FINGERS, N_SENSORS):
            self.offsets = off
            self.range.set_offsets(off)

    async def close(self) -> None:
        if self._sub is not None:
            self._sub.unregister()
        if self._cmd_pub is not None:
            self._cmd_pub.unregister()
        self._sub = self._cmd_pub = None
        self._started = False

    # ------------------------------------------------------------------ samples

    def _on_state(self, m: Any) -> None:
        # rospy thread: stamp and hand off only (no conversion, no locks held by the loop).
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._push, self.clock.now(), m)

    def _push(self, stamp: float, m: Any) -> None:
        if len(self._queue) == self._queue.maxlen:
            self.dropped += 1
        self._queue.append((stamp, m))
        self._last = m
        if self._arrived is not None:
            self._arrived.set()

    async def read(self) -> TactileSample:
        if not self._started or self._arrived is None:
            raise DeviceError("hand not started; call start() first", device="hand",
                              reason="not started")
        while not self._queue:
            self._arrived.clear()
            waiter = asyncio.ensure_future(self._arrived.wait())
            timer = asyncio.ensure_future(self.clock.sleep(self.cfg.sample_timeout))
            try:
                await asyncio.wait({waiter, timer}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                waiter.cancel()
                timer.cancel()
            if not self._queue and timer.done() and not timer.cancelled():
                raise DeviceTimeout(
                    f"no {self._name('hand_state')} for {self.cfg.sample_timeout} s (the ReFlex "
                    "reports every 25 ms); check the reflex_takktile driver node and the hand's "
                    "power and Ethernet", device="hand", reason="timeout")
        stamp, m = self._queue.popleft()
        return self._convert(stamp, m)

    def _convert(self, stamp: float, m: Any) -> TactileSample:
        try:
            fingers = list(m.finger)[:N_FINGERS]
            motors = list(m.motor)
            pressure = np.array([list(f.pressure)[:N_SENSORS] for f in fingers], np.float64)
            if pressure.shape != (N_FINGERS, N_SENSORS) or len(motors) < 4:
                raise ValueError(f"pressure {pressure.shape}, {len(motors)} motors")
            if self.cfg.flex_source == "motor":
                flex = np.array([motors[i].joint_angle for i in range(N_FINGERS)], np.float32)
            else:
                flex = np.array([f.proximal for f in fingers], np.float32)
            preshape = float(motors[3].joint_angle)
        except (AttributeError, IndexError, TypeError, ValueError) as err:
            raise DeviceError(f"malformed {self._name('hand_state')} message ({err}); check the "
                              "reflex_msgs version matches the driver (3 fingers × 9 TakkTile "
                              "sensors, 4 motors)", device="hand", reason="bad message") from err
        # the driver's contact rule (pressure > threshold) with our threshold, not its own
        contact = pressure > self.cfg.contact_threshold
        sat = self.range.saturated(pressure)
        if sat.any():
            pressure = np.where(sat, np.maximum(pressure, TACTILE_SATURATION), pressure)
            contact |= sat
        self._seq += 1
        s = TactileSample(stamp=stamp, seq=self._seq, pressure=pressure.astype(np.float32),
                          contact=contact, flex=flex, preshape=min(max(preshape, -0.1), 3.3),
                          closing=self._closing)
        try:
            s.validate()
        except ValueError as err:
            raise DeviceError(f"malformed {self._name('hand_state')} message ({err})",
                              device="hand", reason="bad message") from err
        return s

    # ------------------------------------------------------------------ commands

    def _require(self) -> None:
        if not self._started:
            raise DeviceError("hand not started; call start() first", device="hand",
                              reason="not started")

    def _angles(self) -> list[float]:
        last = self._last
        if last is None:
            raise DeviceError("no hand_state received yet, so the hand's angles are unknown; "
                              "wait for the first sample", device="hand", reason="no state")
        return [float(last.motor[i].joint_angle) for i in range(4)]

    def _publish(self, pose: list[float], speeds: list[float]) -> None:
        msg = self.msg
        cmd = msg.Command(pose=msg.PoseCommand(f1=pose[0], f2=pose[1], f3=pose[2],
                                               preshape=pose[3]),
                          velocity=msg.VelocityCommand(f1=speeds[0], f2=speeds[1],
                                                       f3=speeds[2], preshape=speeds[3]))
        self._cmd_pub.publish(cmd)
        self._speeds = list(speeds)
        self._preshape_target = pose[3]
        self.commands.append(cmd)

    async def set_velocity(self, flex_velocity: tuple[float, float, float]) -> None:
        self._require()
        v = [float(x) for x in flex_velocity]
        if len(v) != N_FINGERS or not all(np.isfinite(v)):
            raise DeviceError(f"flex velocity must be 3 finite numbers, got {flex_velocity!r}",
                              device="hand", reason="bad command")
        v = [float(np.clip(x, -self.cfg.max_speed, self.cfg.max_speed)) for x in v]
        now = self._angles()
        pose, speeds = list(now), list(self._speeds)
        for k in range(N_FINGERS):
            if v[k] > 0:
                pose[k], speeds[k] = self.cfg.max_travel, v[k]
            elif v[k] < 0:
                pose[k], speeds[k] = 0.0, -v[k]
            # v == 0: hold where it is, at the speed already set (no /set_speed stall)
        pose[3] = self._preshape_target if self._preshape_target is not None else now[3]
        self._closing = any(x > 0 for x in v)
        self._publish(pose, speeds)

    async def set_position(self, flex: tuple[float, float, float], preshape: float) -> None:
        self._require()
        f = [float(x) for x in flex]
        if len(f) != N_FINGERS or not all(np.isfinite([*f, preshape])):
            raise DeviceError(f"flex targets must be 3 finite numbers, got {flex!r}",
                              device="hand", reason="bad command")
        f = [float(np.clip(x, 0.0, self.cfg.max_travel)) for x in f]
        pre = float(np.clip(preshape, 0.0, self.cfg.max_preshape))
        self._closing = False
        # at the hand node's default speeds, as its own PoseCommand handler would
        self._publish([*f, pre], list(self._defaults))

    async def stop(self) -> None:
        """One command: the present joint angles at the speeds already set (no speed change,
        so no /set_speed stall; no zero velocity, which the hand node reads as 'open')."""
        self._require()
        self._closing = False
        self._publish(self._angles(), list(self._speeds))

    # ------------------------------------------------------------------ tactile services

    async def set_firmware_stop(self, ceiling: float | None) -> None:
        """The hand node's tactile stops at ``ceiling`` raw counts (None/0 disables them): it
        holds a finger once any of its sensors reads above the level. A backstop only, and a
        costly one: while it is on, every command waits 120 ms more in the hand node."""
        self._require()
        if not ceiling:
            await self._call("disable_tactile_stops", self.std.Empty)
            return
        level = int(min(max(round(float(ceiling)), 1), 65535))  # FingerPressure is uint16
        req = self.srv.SetTactileThresholdRequest(
            finger=[self.msg.FingerPressure(sensor=[level] * N_SENSORS)
                    for _ in range(N_FINGERS)])
        await self._call("set_tactile_threshold", self.srv.SetTactileThreshold, req)
        await self._call("enable_tactile_stops", self.std.Empty)

    async def calibrate_tactile(self) -> None:
        """Zero the tactile sensors at their present readings (the driver's offsets become
        today's raw values), and learn each sensor's new top of range from it."""
        self._require()
        before = self._last
        await self._call("calibrate_tactile", self.std.Empty)
        if before is not None and self.offsets is not None:
            p = np.array([list(f.pressure)[:N_SENSORS] for f in before.finger[:N_FINGERS]],
                         np.float64)
            self.offsets = self.offsets + p  # raw = pressure + offset, now the new zero
            self.range.set_offsets(self.offsets)
            low = np.argwhere(self.range.headroom < TACTILE_SATURATION)  # type: ignore[operator]
            if low.size:
                self._log.warning(
                    "tactile_headroom_low", sensors=[f"f{k + 1}s{j}" for k, j in low.tolist()],
                    headroom=[float(self.range.headroom[k, j])  # type: ignore[index]
                              for k, j in low.tolist()],
                    hint="these sensors will read as saturated before the cell's pressure "
                         "scale ends; check them on the real hand")
        else:
            self.range.reset()

    async def _call(self, leaf: str, srv_type: Any, *req: Any) -> Any:
        name = self._name(leaf)
        rospy = self.rospy

        def blocking() -> Any:
            rospy.wait_for_service(name, timeout=self.cfg.service_timeout)
            return rospy.ServiceProxy(name, srv_type)(*req)

        try:
            return await aio.wait_for(asyncio.to_thread(blocking),
                                          self.cfg.service_timeout * 2)
        except TimeoutError as err:
            raise DeviceTimeout(f"ROS service {name} did not answer within "
                                f"{self.cfg.service_timeout * 2:.1f} s; check the "
                                "reflex_takktile driver node", device="hand", service=name,
                                reason="timeout") from err
        except rospy.ROSException as err:
            raise DeviceTimeout(f"ROS service {name} is not available ({err}); start the "
                                "reflex_takktile driver (roslaunch reflex reflex_takktile.launch)",
                                device="hand", service=name, reason="no service") from err
        except rospy.ServiceException as err:
            raise DeviceError(f"ROS service {name} failed ({err}); see the driver's log",
                              device="hand", service=name, reason="service failed") from err


@REGISTRY.register("hand", "ros")
def make_ros_hand(options: dict[str, Any], ctx: BackendContext) -> ReflexHand:
    return ReflexHand(build(ReflexRosConfig, options, "hand"), ctx)
