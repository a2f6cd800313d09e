"""The supervisor over real zenoh: tiny device nodes serve the pinned keys (drivers/clients.py)
with cellctl.core.bus.Service, publish tactile and hold liveliness tokens; the real clients, the
real Liveliness watcher and the command server talk to them on loopback."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

from cellctl.commands import CommandServer, query_command
from cellctl.core import aio
from cellctl.core.bus import PRIO_FAST, Service, loopback_pair, open_session, publisher
from cellctl.core.keys import Keys
from cellctl.recorder import TOPICS, Recorder
from cellctl.settings import RecorderSettings
from cellctl.supervisor import Supervisor
from drivers.messages import (
    Ack,
    CloseCommand,
    HandCommand,
    MoveCommand,
    TactileSample,
)
from tests.cellctl.supervisor_fakes import Rig


class DeviceNodes:
    """Serves the rig's fake devices on the bus, as the three driver nodes would."""

    def __init__(self, session: Any, rig: Rig, cell: str) -> None:
        self.s, self.rig, self.keys = session, rig, Keys(cell)
        self.tokens: dict[str, Any] = {}
        self.services: list[Service] = []
        self.seq = 0

    def open(self) -> None:
        k, rig = self.keys, self.rig
        self.tactile = publisher(self.s, k.topic("hand", "tactile"), PRIO_FAST)

        async def move(p: bytes | None) -> Any:
            assert p is not None
            return await rig.arm.move(MoveCommand.decode(p))

        async def stop(p: bytes | None) -> Ack:
            await rig.arm.stop()
            return Ack("stop")

        async def reset(p: bytes | None) -> Ack:
            await rig.arm.reset()
            return Ack("reset")

        async def close(p: bytes | None) -> Any:
            assert p is not None
            cmd = CloseCommand.decode(p)
            res = await rig.hand.close_until(cmd)
            while not rig.hand.queue.empty():  # what the fake hand felt goes on the bus
                t = rig.hand.queue.get_nowait()
                self.seq += 1
                self.tactile.put(TactileSample(
                    stamp=float(self.seq), seq=self.seq, pressure=t.pressure,
                    contact=t.pressure > 5, flex=np.zeros(3, np.float32),
                    closing=t.closing).encode())
            return res

        async def hand(p: bytes | None) -> Ack:
            assert p is not None
            cmd = HandCommand.decode(p)
            if cmd.verb == "open":
                await rig.hand.open()
            elif cmd.verb == "preshape":
                await rig.hand.preshape(cmd.preshape)
            else:
                await rig.hand.stop()
            return Ack(cmd.verb)

        async def capture(p: bytes | None) -> Any:
            from drivers.messages import CaptureRequest

            req = CaptureRequest.decode(p) if p else CaptureRequest()
            if req.reference:
                return await rig.camera.reference()
            return await rig.camera.capture(color=req.color)

        for dev, verb, fn in [("arm", "move", move), ("arm", "stop", stop),
                              ("arm", "reset", reset), ("hand", "close", close),
                              ("hand", "hand", hand), ("camera", "capture", capture)]:
            self.services.append(Service(self.s, k.cmd(dev, verb), fn, device=dev))
        for dev in ("arm", "hand", "camera"):
            self.up(dev)

    def up(self, dev: str) -> None:
        self.tokens[dev] = self.s.liveliness().declare_token(self.keys.alive(dev))

    def down(self, dev: str) -> None:
        self.tokens.pop(dev).undeclare()

    def close(self) -> None:
        for svc in self.services:
            svc.undeclare()
        for tok in self.tokens.values():
            tok.undeclare()
        self.tactile.undeclare()


async def test_full_cycles_over_zenoh_and_the_recording_reads_indexed(tmp_path: Path) -> None:
    a, b = loopback_pair()  # the cell's session listens; devices and the operator connect
    c = b.__class__(connect=list(b.connect))
    with open_session(a) as cell_s, open_session(b) as dev_s, open_session(c) as op:
        rig = Rig("z1")
        nodes = DeviceNodes(dev_s, rig, "z1")
        nodes.open()
        rec = Recorder(tmp_path, RecorderSettings(), cell_id="z1", run_id="zt")
        sup = Supervisor(rig.config, cell_s, rig.policy, features=rig.features,
                         camera_model=rig.world.cam, settings=rig.settings, recorder=rec)
        async with sup:
            server = CommandServer(cell_s, sup)
            await sup.wait_state("idle")
            for _ in range(50):
                if all(sup.alive.values()):
                    break
                await asyncio.sleep(0.05)
            assert sup.alive == {"arm": True, "hand": True, "camera": True}
            assert sup.health.is_ready
            reply = await asyncio.to_thread(query_command, op, "z1", "start", cycles=2,
                                            sender="integrator", timeout=5)
            assert reply.ok, reply.message
            assert await sup.wait_resting(20) == "idle"
            assert sup.successes == 2
            # tactile came through the real subscriber and was recorded at full rate
            await asyncio.sleep(0.1)
            st = await asyncio.to_thread(query_command, op, "z1", "status", timeout=5)
            assert st.status["successes"] == 2
            server.close()
        nodes.close()
    (path,) = rec.files
    with open(path, "rb") as f:
        r = make_reader(f)
        s = r.get_summary()
        assert s is not None
        names = {ch.topic: s.schemas[ch.schema_id].name for ch in s.channels.values()}
        assert names == TOPICS  # every topic, with its schema name
        cmds = [json.loads(m.data) for _, _, m in r.iter_messages(topics=["/ctl/command"])]
        tactile = list(r.iter_messages(topics=["/hand/tactile"]))
    assert [(c_["verb"], c_["sender"], c_["ok"]) for c_ in cmds] == [
        ("start", "integrator", True), ("status", "cellctl-cli", True)]
    assert len(tactile) == 4


async def test_device_that_goes_away_mid_cycle_faults_the_cell() -> None:
    a, b = loopback_pair()
    with open_session(a) as dev_s, open_session(b) as cell_s:
        rig = Rig("z2")
        rig.gate.hang["move"] = 1  # the arm is on its way down
        nodes = DeviceNodes(dev_s, rig, "z2")
        nodes.open()
        sup = Supervisor(rig.config, cell_s, rig.policy, features=rig.features,
                         camera_model=rig.world.cam, settings=rig.settings)
        async with sup:
            for _ in range(50):
                if all(sup.alive.values()):
                    break
                await asyncio.sleep(0.05)
            await sup.start()
            await aio.wait_for(rig.gate.entered.wait(), 10)
            nodes.down("camera")  # its driver exits: the liveliness token goes
            assert await sup.wait_state("fault", timeout=5) == "fault"
            assert sup.last_fault is not None and sup.last_fault["device"] == "camera"
            assert rig.arm.stops == 1 and rig.hand.stops == 1  # stopped over the bus
            nodes.up("camera")
            for _ in range(50):
                if sup.alive["camera"]:
                    break
                await asyncio.sleep(0.05)
            assert sup.alive["camera"]
            rig.gate.release.set()
        nodes.close()
