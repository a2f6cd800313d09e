"""A fake ``rospy`` plus fake ``reflex_msgs`` / ``std_srvs`` modules, and a fake ReFlex TakkTile
driver node behind them, injected through ``sys.modules``.

The fake driver publishes ``/reflex_takktile/hand_state`` from its own thread every 25 ms (or
``speedup`` × faster), closes its fingers at the commanded velocity or toward a commanded pose,
presses each finger into a compliant object beyond a contact angle (per-sensor pressure rising
with flex past contact, saturating at 127 counts, with an offset that ``calibrate_tactile``
zeroes), applies the firmware tactile stop when enabled, and records every publication and
service call.
"""

from __future__ import annotations

import sys
import threading
import time
import types
from dataclasses import dataclass, field
from typing import Any

import numpy as np

PREFIX = "/reflex_takktile"
SATURATION = 127.0
N_SENSORS = 9


# ---------------------------------------------------------------- message classes


class _Msg:
    _fields: tuple[tuple[str, Any], ...] = ()

    def __init__(self, *args: Any, **kw: Any) -> None:
        for (name, _default), value in zip(self._fields, args, strict=False):
            kw.setdefault(name, value)
        for name, default in self._fields:
            v = kw.pop(name, None)
            setattr(self, name, default() if v is None and callable(default) else
                    (default if v is None else v))
        if kw:
            raise TypeError(f"{type(self).__name__} has no field(s) {sorted(kw)}")

    def __repr__(self) -> str:
        body = ", ".join(f"{n}={getattr(self, n)!r}" for n, _ in self._fields)
        return f"{type(self).__name__}({body})"


class Finger(_Msg):
    _fields = (("proximal", 0.0), ("distal_approx", 0.0),
               ("contact", lambda: [False] * N_SENSORS), ("pressure", lambda: [0.0] * N_SENSORS))


class Motor(_Msg):
    _fields = (("joint_angle", 0.0), ("raw_angle", 0.0), ("velocity", 0.0), ("load", 0.0),
               ("voltage", 0.0), ("temperature", 0), ("error_state", ""))


class Hand(_Msg):
    _fields = (("finger", lambda: [Finger() for _ in range(3)]),
               ("motor", lambda: [Motor() for _ in range(4)]))


class PoseCommand(_Msg):
    _fields = (("f1", 0.0), ("f2", 0.0), ("f3", 0.0), ("preshape", 0.0))


class VelocityCommand(_Msg):
    _fields = (("f1", 0.0), ("f2", 0.0), ("f3", 0.0), ("preshape", 0.0))


class FingerPressure(_Msg):
    _fields = (("sensor", lambda: [0] * N_SENSORS),)


class SetTactileThresholdRequest(_Msg):
    _fields = (("finger", lambda: [FingerPressure() for _ in range(3)]),)


class SetTactileThreshold:
    _request_class = SetTactileThresholdRequest


class Empty:
    pass


class ROSException(Exception):
    pass


class ServiceException(Exception):
    pass


# ---------------------------------------------------------------- the fake ROS graph + driver


@dataclass
class FakeReflexDriver:
    """The ROS graph (publishers, subscribers, services) and the reflex_takktile node."""

    speedup: float = 1.0  # hand_state every 25 ms / speedup of wall time (sim time stays 25 ms)
    period: float = 0.025
    contact_angle: tuple[float, float, float] = (1.0, 1.1, 0.9)  # rad of flex at first touch
    stiffness: float = 120.0  # counts per rad pressed past contact (proximal sensors)
    offset: float = 4.0  # raw offset before calibrate_tactile
    services_available: bool = True
    service_fails: set[str] = field(default_factory=set)
    malformed: bool = False  # publish hand_state with 8 sensors on finger 0
    publishing: bool = True
    published: list[tuple[str, Any]] = field(default_factory=list)
    service_calls: list[tuple[str, Any]] = field(default_factory=list)
    init_calls: list[tuple[str, dict[str, Any]]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.lock = threading.RLock()
        self.subscribers: dict[str, list[Any]] = {}
        self.motor = np.zeros(4)  # f1 f2 f3 preshape, rad
        self.velocity = np.zeros(4)
        self.target: np.ndarray | None = None
        self.calibrated = False
        self.thresholds = np.full((3, N_SENSORS), 15.0)
        self.stops_enabled = False
        self._thread: threading.Thread | None = None
        self._running = False
        self.ticks = 0

    # ---- ROS plumbing used by the fake rospy module

    def publish(self, topic: str, msg: Any) -> None:
        with self.lock:
            self.published.append((topic, msg))
            if topic == PREFIX + "/command_velocity":
                self.target = None
                self.velocity = np.array([msg.f1, msg.f2, msg.f3, msg.preshape], float)
            elif topic == PREFIX + "/command_position":
                self.velocity = np.zeros(4)
                self.target = np.array([msg.f1, msg.f2, msg.f3, msg.preshape], float)

    def call_service(self, name: str, req: tuple[Any, ...]) -> Any:
        with self.lock:
            self.service_calls.append((name, req))
            if name in self.service_fails:
                raise ServiceException(f"service [{name}] responded with an error")
            leaf = name.rsplit("/", 1)[-1]
            if leaf == "calibrate_tactile":
                self.calibrated = True
            elif leaf == "enable_tactile_stops":
                self.stops_enabled = True
            elif leaf == "disable_tactile_stops":
                self.stops_enabled = False
            elif leaf == "set_tactile_threshold":
                self.thresholds = np.array([f.sensor for f in req[0].finger], float)
            return None

    # ---- the hand model

    def pressure(self) -> np.ndarray:
        flex = self.motor[:3]
        press = np.zeros((3, N_SENSORS))
        weights = np.array([0.6, 0.8, 1.0, 0.8, 0.6, 0.9, 1.0, 0.7, 0.4])
        for k in range(3):
            depth = max(0.0, flex[k] - self.contact_angle[k])
            press[k] = self.stiffness * depth * weights
        if not self.calibrated:
            press += self.offset
        return np.minimum(press, SATURATION)

    def step(self, dt: float) -> None:
        with self.lock:
            if self.target is not None:
                err = self.target - self.motor
                self.motor += np.clip(err, -2.0 * dt, 2.0 * dt)
            else:
                v = self.velocity.copy()
                if self.stops_enabled:
                    over = (self.pressure() >= self.thresholds).any(axis=1)
                    v[:3][over & (v[:3] > 0)] = 0.0
                self.motor += v * dt
            self.motor[:3] = np.clip(self.motor[:3], 0.0, 3.6)
            self.motor[3] = np.clip(self.motor[3], 0.0, 1.6)

    def hand_state(self) -> Hand:
        with self.lock:
            p = self.pressure()
            fingers = []
            for k in range(3):
                n = 8 if (self.malformed and k == 0) else N_SENSORS
                fingers.append(Finger(proximal=float(self.motor[k]) * 0.8,
                                      distal_approx=float(self.motor[k]) * 0.3,
                                      pressure=[float(x) for x in p[k][:n]],
                                      contact=[bool(x) for x in (p[k] >= self.thresholds[k])][:n]))
            motors = [Motor(joint_angle=float(a)) for a in self.motor]
            return Hand(finger=fingers, motor=motors)

    def tick(self) -> None:
        """One firmware period: move, then publish hand_state to every subscriber."""
        self.step(self.period)
        with self.lock:
            self.ticks += 1
            subs = list(self.subscribers.get(PREFIX + "/hand_state", []))
            publishing = self.publishing
        if publishing:
            m = self.hand_state()
            for cb in subs:
                cb(m)

    def start(self) -> None:
        self._running = True

        def run() -> None:
            nxt = time.monotonic()
            while self._running:
                self.tick()
                nxt += self.period / self.speedup
                time.sleep(max(0.0, nxt - time.monotonic()))

        self._thread = threading.Thread(target=run, name="fake-reflex", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(2)

    def topics(self, topic: str) -> list[Any]:
        with self.lock:
            return [m for t, m in self.published if t == topic]


def make_modules(driver: FakeReflexDriver) -> dict[str, types.ModuleType]:
    rospy = types.ModuleType("rospy")

    class Publisher:
        def __init__(self, topic: str, data_class: Any, queue_size: int | None = None) -> None:
            self.topic, self.data_class = topic, data_class
            self.unregistered = False

        def publish(self, msg: Any) -> None:
            if not isinstance(msg, self.data_class):
                raise ROSException(f"publish {type(msg).__name__} on a {self.data_class} topic")
            driver.publish(self.topic, msg)

        def unregister(self) -> None:
            self.unregistered = True

    class Subscriber:
        def __init__(self, topic: str, data_class: Any, callback: Any,
                     queue_size: int | None = None) -> None:
            self.topic, self.callback = topic, callback
            with driver.lock:
                driver.subscribers.setdefault(topic, []).append(callback)

        def unregister(self) -> None:
            with driver.lock:
                subs = driver.subscribers.get(self.topic, [])
                if self.callback in subs:
                    subs.remove(self.callback)

    class ServiceProxy:
        def __init__(self, name: str, service_class: Any) -> None:
            self.name = name

        def __call__(self, *req: Any) -> Any:
            return driver.call_service(self.name, req)

    def wait_for_service(name: str, timeout: float | None = None) -> None:
        if not driver.services_available:
            time.sleep(min(timeout or 0.0, 0.05))
            raise ROSException(f"timeout exceeded while waiting for service {name}")

    def init_node(name: str, **kw: Any) -> None:
        driver.init_calls.append((name, kw))

    rospy.Publisher = Publisher  # type: ignore[attr-defined]
    rospy.Subscriber = Subscriber  # type: ignore[attr-defined]
    rospy.ServiceProxy = ServiceProxy  # type: ignore[attr-defined]
    rospy.wait_for_service = wait_for_service  # type: ignore[attr-defined]
    rospy.init_node = init_node  # type: ignore[attr-defined]
    rospy.ROSException = ROSException  # type: ignore[attr-defined]
    rospy.ServiceException = ServiceException  # type: ignore[attr-defined]
    rospy.is_shutdown = lambda: False  # type: ignore[attr-defined]

    msg = types.ModuleType("reflex_msgs.msg")
    for cls in (Hand, Finger, Motor, PoseCommand, VelocityCommand, FingerPressure):
        setattr(msg, cls.__name__, cls)
    srv = types.ModuleType("reflex_msgs.srv")
    srv.SetTactileThreshold = SetTactileThreshold  # type: ignore[attr-defined]
    srv.SetTactileThresholdRequest = SetTactileThresholdRequest  # type: ignore[attr-defined]
    pkg = types.ModuleType("reflex_msgs")
    pkg.msg, pkg.srv = msg, srv  # type: ignore[attr-defined]
    std = types.ModuleType("std_srvs.srv")
    std.Empty = Empty  # type: ignore[attr-defined]
    std_pkg = types.ModuleType("std_srvs")
    std_pkg.srv = std  # type: ignore[attr-defined]
    return {"rospy": rospy, "reflex_msgs": pkg, "reflex_msgs.msg": msg, "reflex_msgs.srv": srv,
            "std_srvs": std_pkg, "std_srvs.srv": std}


def install(monkeypatch: Any, driver: FakeReflexDriver) -> None:
    """Put the fake modules in ``sys.modules`` for one test (monkeypatch undoes it)."""
    for name, mod in make_modules(driver).items():
        monkeypatch.setitem(sys.modules, name, mod)
