"""The hand node: the ReFlex bridge (drivers/reflex/bridge.py) wired to the bus.

``hand/tactile`` carries every sample (PRIO_FAST) — published after the bridge has decided on
it, so publishing never delays a stop; ``hand/cmd/close`` runs the edge-enforced close and
replies with the CloseResult, also published on ``hand/close_result``; ``hand/cmd/hand`` opens,
sets the preshape, stops, or eases the grip. On the Pi this node runs alone: ``cellctl driver
hand --backend ros``.

"ease" (the supervisor's grip guard while holding) is served here, not by the bridge: it opens
each finger by its own amount from the bridge's latest sample through the backend's per-finger
``set_position`` (the ROS and sim backends both have it), under the bridge's command lock. The
bridge's own verbs move all three fingers to one flex, which would close a lower finger further
onto the head; and the bridge stays as mutation-tested. An ease is refused during a close (the
edge owns the fingers then) and after an open (from a sample taken before the open landed it
would curl the fingers back in).
"""

from __future__ import annotations

from typing import Any

import zenoh

from cellctl.core.bus import PRIO_FAST
from cellctl.core.clock import Clock
from cellctl.core.errors import CommandRefused, DeviceError
from cellctl.core.keys import Keys
from drivers.base import Hand
from drivers.messages import Ack, CloseCommand, CloseResult, HandCommand, TactileSample
from drivers.node import Node, build_config, decode_payload
from drivers.reflex.bridge import Bridge, BridgeConfig


def hand_node_config(data: dict[str, Any]) -> BridgeConfig:
    return build_config(BridgeConfig, data, "hand.node")


class HandNode(Node):
    device = "hand"

    def __init__(self, session: zenoh.Session, keys: Keys, backend: Hand, clock: Clock,
                 config: BridgeConfig | None = None) -> None:
        super().__init__(session, keys, backend, clock)
        self.bridge = Bridge(backend, clock, config, on_sample=self._on_sample,
                             on_result=self._on_result)
        self.published = 0
        self._opened = False  # the last motion verb was "open": nothing is held to ease

    def declare(self) -> None:
        self._tactile = self.publisher("tactile", PRIO_FAST)
        self._results = self.publisher("close_result", PRIO_FAST)
        self.service("close", self._close)
        self.service("hand", self._command)
        self.spawn(self.bridge.run(), "bridge")

    async def halt(self) -> None:
        if self.bridge.closing:
            await self.bridge.stop()

    def _on_sample(self, s: TactileSample) -> None:
        self._tactile.put(s.encode())
        self.published += 1

    def _on_result(self, r: CloseResult) -> None:
        self._results.put(r.encode())

    async def _close(self, payload: bytes | None) -> CloseResult:
        cmd = decode_payload(payload, CloseCommand, "hand/cmd/close")
        self._opened = False
        self.log.info("close", thresholds=cmd.thresholds.tolist(), ceiling=cmd.ceiling,
                      speed=cmd.speed, final_speed=cmd.final_speed)
        return await self.bridge.close_until(cmd)

    async def _command(self, payload: bytes | None) -> Ack:
        cmd = decode_payload(payload, HandCommand, "hand/cmd/hand")
        self.log.info("hand_command", verb=cmd.verb, preshape=cmd.preshape, ease=cmd.ease)
        if cmd.verb == "ease":
            return await self._ease(cmd)
        ack = await self.bridge.command(cmd)
        if cmd.verb != "stop":
            self._opened = cmd.verb == "open"
        return ack

    async def _ease(self, cmd: HandCommand) -> Ack:
        bridge = self.bridge
        if bridge.closing:
            raise CommandRefused("cannot ease the grip while the hand is closing (the edge "
                                 "stops it); stop the close first", state="closing", verb="ease")
        if self._opened:
            raise CommandRefused("the hand was told to open: there is no grip to ease",
                                 state="open", verb="ease")
        latest = bridge.latest
        if latest is None:
            raise DeviceError("no tactile sample yet, so the fingers' flex is unknown; wait "
                              "for the hand's stream", device="hand", reason="no state")
        assert cmd.ease is not None  # validate() pairs it with the verb
        now = [float(f) for f in latest.flex]
        target = (max(0.0, now[0] - cmd.ease[0]), max(0.0, now[1] - cmd.ease[1]),
                  max(0.0, now[2] - cmd.ease[2]))
        async with bridge._lock:  # never between a stop and what it stops
            await self.backend.set_position(target, float(latest.preshape))
        return Ack(cmd.verb, float(self.clock.now()))
