"""A strict Foxglove WebSocket protocol client for the tests (``foxglove.websocket.v1``; the
SDK's server answers as ``foxglove.sdk.v1``), written against the protocol's public spec, not
against foxglove-sdk: the ``websockets`` library for the transport, JSON control messages
(serverInfo, advertise, subscribe), binary message-data frames (opcode 0x01, u32 subscription
id, u64 log time, payload), and each payload decoded the way Foxglove decodes it — protobuf
through the advertised FileDescriptorSet (the ``protobuf`` library), JSON against the advertised
JSON schema's properties.
"""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import websockets

from cellctl.core import aio

# the protocol's two names: the original and the one foxglove-sdk servers answer with
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
OP_MESSAGE_DATA = 0x01
OP_TIME = 0x02


@dataclass
class ChannelInfo:
    id: int
    topic: str
    encoding: str
    schema_name: str
    schema: str
    schema_encoding: str

    @classmethod
    def parse(cls, c: dict[str, Any]) -> ChannelInfo:
        for key, kind in (("id", int), ("topic", str), ("encoding", str), ("schemaName", str),
                          ("schema", str)):
            if not isinstance(c.get(key), kind):
                raise AssertionError(f"advertised channel lacks a valid {key!r}: {c}")
        return cls(c["id"], c["topic"], c["encoding"], c["schemaName"], c["schema"],
                   str(c.get("schemaEncoding", "")))


def _decoder(ch: ChannelInfo) -> Any:
    if ch.encoding == "json":
        schema = json.loads(ch.schema)
        props = set(schema.get("properties", {}))
        closed = schema.get("additionalProperties") is False

        def dec_json(data: bytes) -> Any:
            msg = json.loads(data)
            if not isinstance(msg, dict):
                raise AssertionError(f"{ch.topic}: not a JSON object")
            extra = set(msg) - props
            if closed and extra:
                raise AssertionError(f"{ch.topic}: fields {extra} are not in its schema")
            return msg
        return dec_json
    if ch.encoding == "protobuf":
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ch.schema))
        pool = descriptor_pool.DescriptorPool()
        for fd in fds.file:
            pool.Add(fd)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(ch.schema_name))

        def dec_pb(data: bytes) -> Any:
            return cls.FromString(data)
        return dec_pb
    raise AssertionError(f"{ch.topic}: unexpected encoding {ch.encoding!r}")


@dataclass
class Viewer:
    url: str
    server_info: dict[str, Any] = field(default_factory=dict)
    channels: dict[int, ChannelInfo] = field(default_factory=dict)
    received: dict[str, list[tuple[int, Any]]] = field(default_factory=dict)
    _ws: Any = None
    _subs: dict[int, ChannelInfo] = field(default_factory=dict)
    _decoders: dict[int, Any] = field(default_factory=dict)
    _next_sub: int = 1
    _reader: asyncio.Task[None] | None = None
    errors: list[str] = field(default_factory=list)

    async def connect(self, timeout: float = 10.0) -> Viewer:
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        while True:
            try:
                self._ws = await websockets.connect(self.url, subprotocols=SUBPROTOCOLS,
                                                    max_size=None, open_timeout=2)
                break
            except OSError:
                if loop.time() > end:
                    raise
                await asyncio.sleep(0.1)
        assert self._ws.subprotocol in SUBPROTOCOLS
        first = json.loads(await aio.wait_for(self._ws.recv(), timeout))
        assert first.get("op") == "serverInfo", first
        self.server_info = first
        self._reader = asyncio.create_task(self._read())
        return self

    async def wait_channels(self, topics: set[str], timeout: float = 10.0) -> None:
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        while not topics <= {c.topic for c in self.channels.values()}:
            if loop.time() > end:
                raise AssertionError(f"never advertised: {topics - self.topics()}")
            await asyncio.sleep(0.05)

    def topics(self) -> set[str]:
        return {c.topic for c in self.channels.values()}

    async def subscribe_all(self) -> None:
        subs = []
        for ch in self.channels.values():
            if ch.id in {c.id for c in self._subs.values()}:
                continue
            sid = self._next_sub
            self._next_sub += 1
            self._subs[sid] = ch
            self._decoders[sid] = _decoder(ch)
            subs.append({"id": sid, "channelId": ch.id})
        await self._ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def _read(self) -> None:
        try:
            async for frame in self._ws:
                if isinstance(frame, str):
                    self._control(json.loads(frame))
                else:
                    self._binary(frame)
        except websockets.ConnectionClosed:
            return

    def _control(self, msg: dict[str, Any]) -> None:
        op = msg.get("op")
        if op == "advertise":
            for c in msg["channels"]:
                ch = ChannelInfo.parse(c)
                self.channels[ch.id] = ch
        elif op == "unadvertise":
            for cid in msg["channelIds"]:
                self.channels.pop(cid, None)

    def _binary(self, frame: bytes) -> None:
        op = frame[0]
        if op == OP_TIME:
            return
        if op != OP_MESSAGE_DATA:
            self.errors.append(f"unknown binary opcode {op}")
            return
        sid, log_time = struct.unpack_from("<IQ", frame, 1)
        ch = self._subs.get(sid)
        if ch is None:
            self.errors.append(f"message for unknown subscription {sid}")
            return
        try:
            msg = self._decoders[sid](frame[13:])
        except Exception as err:  # a payload Foxglove could not decode either
            self.errors.append(f"{ch.topic}: {type(err).__name__}: {err}")
            return
        self.received.setdefault(ch.topic, []).append((log_time, msg))

    async def close(self) -> None:
        if self._ws is not None:
            await self._ws.close()
        if self._reader is not None:
            await asyncio.wait({self._reader}, timeout=5)


_SPAWNED = """
import asyncio, sys, time
sys.path.insert(0, {root!r})
from tests.cellctl.foxglove_ws import Viewer

async def main():
    v = await Viewer({url!r}).connect(timeout=30)
    await v.wait_channels({{"/cell/cycle", "/camera/depth", "/hand/tactile"}})
    await v.subscribe_all()
    print("subscribed", flush=True)
    if {mode!r} == "stall":
        time.sleep(3600)  # blocks its loop: nobody reads the socket any more
    while True:
        await asyncio.sleep(1.0)
        print(sum(len(x) for x in v.received.values()), flush=True)

asyncio.run(main())
"""


def spawn_viewer(url: str, mode: str = "read") -> subprocess.Popen[str]:
    """A viewer in its own process, subscribed to every channel once this returns: ``read``
    keeps reading (and prints how many messages it has every second), ``stall`` never reads
    its socket again (a frozen laptop). The caller kills it (``proc.kill()``)."""
    root = str(Path(__file__).resolve().parents[2])
    proc = subprocess.Popen([sys.executable, "-c", _SPAWNED.format(root=root, url=url,
                                                                    mode=mode)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line.startswith("subscribed"):
        proc.kill()
        proc.wait()
        raise RuntimeError(f"the viewer did not subscribe: {line!r}")
    return proc
