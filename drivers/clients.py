"""Supervisor-side proxies of the three device nodes, over zenoh. Pinned key layout:

arm     pub  cell/<id>/arm/state          ArmState        (PRIO_STATE, ~50 Hz and on change)
        qry  cell/<id>/arm/cmd/move       MoveCommand  -> ArmState  (replies on arrival)
        qry  cell/<id>/arm/cmd/stop       -            -> Ack       (halt now)
        qry  cell/<id>/arm/cmd/reset      -            -> Ack       (clear protective stop)
hand    pub  cell/<id>/hand/tactile       TactileSample   (PRIO_FAST, every sample, 40 Hz)
        pub  cell/<id>/hand/close_result  CloseResult     (PRIO_FAST, when a close ends)
        qry  cell/<id>/hand/cmd/close     CloseCommand -> CloseResult (edge-enforced close)
        qry  cell/<id>/hand/cmd/hand      HandCommand  -> Ack       (open / preshape / stop / ease)
camera  qry  cell/<id>/camera/cmd/capture CaptureRequest -> DepthFrame (queried at PRIO_BULK)
        pub  cell/<id>/camera/depth       DepthFrame      (PRIO_BULK, optional streaming)
all     liveliness token cell/<id>/<device>/alive

Every call has a deadline; errors come back typed (see cellctl.core.bus.query). Commands are
queried at PRIO_CONTROL; a capture at PRIO_BULK, because since zenoh 1.10 a reply travels at its
query's priority: a 434 kB depth frame asked for at REAL_TIME would go out ahead of the 40 Hz
tactile stream on the same link (docs/architecture.md, pitfalls).
"""

from __future__ import annotations

from collections.abc import Sequence

import zenoh

from cellctl.core.bus import PRIO_BULK, Inbox, decode_sample, query
from cellctl.core.errors import WireError
from cellctl.core.keys import Keys
from drivers.messages import (
    Ack,
    ArmState,
    CaptureRequest,
    CloseCommand,
    CloseResult,
    DepthFrame,
    HandCommand,
    MoveCommand,
    TactileSample,
)


class _Client:
    device: str = ""

    def __init__(self, session: zenoh.Session, keys: Keys, deadline: float = 5.0) -> None:
        self.session = session
        self.keys = keys
        self.deadline = deadline

    def key(self, verb: str) -> str:
        return self.keys.cmd(self.device, verb)


class ArmClient(_Client):
    device = "arm"

    async def move(self, cmd: MoveCommand, timeout: float | None = None) -> ArmState:
        return await query(self.session, self.key("move"), cmd, ArmState,
                           timeout=timeout or self.deadline, device=self.device)

    async def stop(self) -> None:
        await query(self.session, self.key("stop"), None, Ack, timeout=self.deadline,
                    device=self.device)

    async def reset(self) -> None:
        await query(self.session, self.key("reset"), None, Ack, timeout=self.deadline,
                    device=self.device)

    def states(self, maxsize: int = 64) -> Inbox:
        """Subscribe to the arm state stream (decode with ``ArmClient.decode``)."""
        return Inbox(self.session, self.keys.topic("arm", "state"), maxsize=maxsize)

    @staticmethod
    def decode(sample: zenoh.Sample) -> ArmState:
        return decode_sample(sample, ArmState)


class HandClient(_Client):
    device = "hand"

    async def close_until(self, cmd: CloseCommand, timeout: float | None = None) -> CloseResult:
        """Edge-enforced close; the bridge stops in the sample a threshold is reached."""
        return await query(self.session, self.key("close"), cmd, CloseResult,
                           timeout=timeout or (cmd.timeout + self.deadline), device=self.device)

    async def command(self, cmd: HandCommand, timeout: float | None = None) -> Ack:
        return await query(self.session, self.key("hand"), cmd, Ack,
                           timeout=timeout or self.deadline, device=self.device)

    async def open(self) -> None:
        await self.command(HandCommand("open"))

    async def preshape(self, angle: float, flex: float | None = None) -> None:
        """Preshape (rad); with ``flex`` also pre-curl the fingers to it (rad)."""
        await self.command(HandCommand("preshape", preshape=angle, flex=flex))

    async def stop(self) -> None:
        await self.command(HandCommand("stop"))

    async def ease(self, by: Sequence[float]) -> None:
        """Open each finger by ``by[k]`` rad from where it is (the grip guard while holding)."""
        await self.command(HandCommand("ease", ease=[float(v) for v in by]))

    def tactile(self, maxsize: int = 512) -> Inbox:
        return Inbox(self.session, self.keys.topic("hand", "tactile"), maxsize=maxsize)

    @staticmethod
    def decode(sample: zenoh.Sample) -> TactileSample:
        return decode_sample(sample, TactileSample)


class CameraClient(_Client):
    device = "camera"

    async def capture(self, color: bool = True, timeout: float | None = None) -> DepthFrame:
        frame = await query(self.session, self.key("capture"), CaptureRequest(color=color),
                            DepthFrame, timeout=timeout or self.deadline, device=self.device,
                            priority=PRIO_BULK)
        return frame

    async def reference(self, timeout: float | None = None) -> DepthFrame:
        frame = await query(self.session, self.key("capture"), CaptureRequest(reference=True,
                            color=False), DepthFrame, timeout=timeout or self.deadline,
                            device=self.device, priority=PRIO_BULK)
        if not frame.reference:
            raise WireError("camera answered a reference request with a live frame",
                            device=self.device)
        return frame


__all__ = ["PRIO_BULK", "ArmClient", "CameraClient", "HandClient"]
