"""b-CAP: DENSO's binary protocol for ORiN/CAO calls over TCP (RC8 controllers listen on 5007).

Wire format (little endian), as DENSO's public b-CAP sources define it:

    SOH 0x01 | length u32 (whole packet, SOH..EOT) | serial u16 | reserved u16 (version/retry)
    | function id i32 (request) or HRESULT i32 (reply) | argc u16
    | argc × ( data length u32 | vt u16 | element count u32 | payload ) | EOT 0x04

A VARIANT payload is the COM value: scalars little endian, BSTR as a u32 byte length + UTF-16LE,
arrays as ``count`` packed elements, a VARIANT array as ``count`` × (vt u16, count u32, payload)
without the per-argument length prefix. A reply echoes the request's serial; a reply whose
HRESULT is S_EXECUTING (0x900) only says "still working" and the final reply follows.

Timing follows DENSO's own clients, not a guess: the controller sends S_EXECUTING every ``WDT``
ms while a call runs, but only when ``ServiceStart`` asked for it (``WDT=400`` in
DENSORobot/denso_robot_ros bcap_service/src/bcap_service.cpp; without it the reference server's
interval is INFINITE, bcap_core/include/bcap_core/bCAPServer/bcap_server.h INIT_WDT_INTERVAL). So
the client times out per *receive* (DENSORobot/orin_bcap Python/bCAPClient/bcapclient.py
``_recv_with_select``: every packet, keep-alives included, restarts the wait), and a whole call
only has a generous deadline of its own (Motor on blocks until the motors are powered).

This module has the codec and an asyncio client. Policy (what an error means for the arm) lives
in :mod:`drivers.denso.arm`.
"""

from __future__ import annotations

import asyncio
import contextlib
import struct
from dataclasses import dataclass
from typing import Any

from cellctl.core import aio
from cellctl.core.errors import DeviceError, DeviceTimeout

SOH = 0x01
EOT = 0x04
HEADER = struct.Struct("<BIHHiH")  # SOH, length, serial, reserved, id/HRESULT, argc
MIN_PACKET = HEADER.size + 1  # header + EOT (16 bytes)
MAX_PACKET = 16 * 1024 * 1024  # refuse absurd lengths instead of allocating them

S_OK = 0
S_EXECUTING = 0x00000900
E_TIMEOUT = 0x80000900 - (1 << 32)  # signed form of 0x80000900 (ORiN timeout)
E_INVALIDARG = 0x80070057 - (1 << 32)

# ---------------------------------------------------------------- VARIANT types (COM numbering)
VT_EMPTY = 0
VT_NULL = 1
VT_I2 = 2
VT_I4 = 3
VT_R4 = 4
VT_R8 = 5
VT_CY = 6
VT_DATE = 7
VT_BSTR = 8
VT_ERROR = 10
VT_BOOL = 11
VT_VARIANT = 12
VT_UI1 = 17
VT_UI2 = 18
VT_UI4 = 19
VT_I8 = 20
VT_UI8 = 21
VT_ARRAY = 0x2000

_SCALAR: dict[int, str] = {
    VT_I2: "h", VT_I4: "i", VT_R4: "f", VT_R8: "d", VT_CY: "q", VT_DATE: "d", VT_ERROR: "i",
    VT_BOOL: "h", VT_UI1: "B", VT_UI2: "H", VT_UI4: "I", VT_I8: "q", VT_UI8: "Q",
}

# ---------------------------------------------------------------- function ids (b-CAP spec)
ID_SERVICE_START = 1
ID_SERVICE_STOP = 2
ID_CONTROLLER_CONNECT = 3
ID_CONTROLLER_DISCONNECT = 4
ID_CONTROLLER_GETROBOT = 7
ID_CONTROLLER_EXECUTE = 17
ID_ROBOT_EXECUTE = 64
ID_ROBOT_CHANGE = 66
ID_ROBOT_HALT = 70
ID_ROBOT_MOVE = 72
ID_ROBOT_RELEASE = 84

FUNCTION_NAMES = {
    ID_SERVICE_START: "service_start", ID_SERVICE_STOP: "service_stop",
    ID_CONTROLLER_CONNECT: "controller_connect",
    ID_CONTROLLER_DISCONNECT: "controller_disconnect",
    ID_CONTROLLER_GETROBOT: "controller_getrobot", ID_CONTROLLER_EXECUTE: "controller_execute",
    ID_ROBOT_EXECUTE: "robot_execute", ID_ROBOT_CHANGE: "robot_change",
    ID_ROBOT_HALT: "robot_halt", ID_ROBOT_MOVE: "robot_move",
    ID_ROBOT_RELEASE: "robot_release",
}


class BCapCodecError(ValueError):
    """Bytes that are not a valid b-CAP packet / VARIANT."""


@dataclass(frozen=True)
class Variant:
    """An explicitly typed VARIANT, for when Python's type does not say it (e.g. a VT_UI4
    handle, a VT_R4 array)."""

    vt: int
    value: Any


def hresult_hex(hr: int) -> str:
    return f"0x{hr & 0xFFFFFFFF:08X}"


def failed(hr: int) -> bool:
    return hr < 0  # HRESULT severity bit


def _infer(value: Any) -> Variant:
    if isinstance(value, Variant):
        return value
    if value is None:
        return Variant(VT_EMPTY, None)
    if isinstance(value, bool):
        return Variant(VT_BOOL, value)
    if isinstance(value, int):
        return Variant(VT_I4, value)
    if isinstance(value, float):
        return Variant(VT_R8, value)
    if isinstance(value, str):
        return Variant(VT_BSTR, value)
    if isinstance(value, (bytes, bytearray)):
        return Variant(VT_ARRAY | VT_UI1, bytes(value))
    if isinstance(value, (list, tuple)):
        items = list(value)
        if not items:
            return Variant(VT_EMPTY, None)
        kinds = {type(v) for v in items}
        if len(kinds) == 1 and not isinstance(items[0], (Variant, list, tuple, bytes)):
            base = _infer(items[0]).vt
            return Variant(VT_ARRAY | base, items)
        return Variant(VT_ARRAY | VT_VARIANT, items)
    if hasattr(value, "tolist"):  # numpy arrays / scalars
        return _infer(value.tolist())
    raise BCapCodecError(f"cannot encode {type(value).__name__} as a VARIANT")


def _pack_scalar(vt: int, v: Any) -> bytes:
    if vt == VT_BSTR:
        raw = str(v).encode("utf-16-le")
        return struct.pack("<I", len(raw)) + raw
    if vt == VT_BOOL:
        return struct.pack("<h", -1 if v else 0)  # VARIANT_TRUE is -1
    try:
        return struct.pack("<" + _SCALAR[vt], v)
    except KeyError:
        raise BCapCodecError(f"VARIANT type {vt} is not supported") from None
    except struct.error as err:
        raise BCapCodecError(f"value {v!r} does not fit VARIANT type {vt}: {err}") from None


def encode_variant(value: Any) -> bytes:
    """vt u16 | count u32 | payload (no data-length prefix)."""
    var = _infer(value)
    vt = var.vt
    if vt in (VT_EMPTY, VT_NULL):
        return struct.pack("<HI", vt, 1)
    if vt & VT_ARRAY:
        base = vt & ~VT_ARRAY
        items = var.value
        if base == VT_UI1:
            raw = bytes(items)
            return struct.pack("<HI", vt, len(raw)) + raw
        if base == VT_VARIANT:
            return struct.pack("<HI", vt, len(items)) + b"".join(encode_variant(i) for i in items)
        return struct.pack("<HI", vt, len(items)) + b"".join(_pack_scalar(base, i) for i in items)
    return struct.pack("<HI", vt, 1) + _pack_scalar(vt, var.value)


def _unpack_scalar(vt: int, buf: bytes, off: int) -> tuple[Any, int]:
    if vt == VT_BSTR:
        if off + 4 > len(buf):
            raise BCapCodecError("BSTR length runs past the end of the packet")
        (n,) = struct.unpack_from("<I", buf, off)
        off += 4
        if n % 2 or off + n > len(buf):
            raise BCapCodecError("BSTR payload is truncated or not UTF-16")
        return buf[off:off + n].decode("utf-16-le", errors="replace"), off + n
    try:
        fmt = "<" + _SCALAR[vt]
    except KeyError:
        raise BCapCodecError(f"VARIANT type {vt} is not supported") from None
    size = struct.calcsize(fmt)
    if off + size > len(buf):
        raise BCapCodecError(f"VARIANT type {vt} runs past the end of the packet")
    (v,) = struct.unpack_from(fmt, buf, off)
    if vt == VT_BOOL:
        v = v != 0
    return v, off + size


def decode_variant(buf: bytes, off: int = 0) -> tuple[Any, int]:
    """Decode one VARIANT at ``off``; returns (python value, new offset)."""
    if off + 6 > len(buf):
        raise BCapCodecError("VARIANT header runs past the end of the packet")
    vt, count = struct.unpack_from("<HI", buf, off)
    off += 6
    if vt in (VT_EMPTY, VT_NULL):
        return None, off
    if vt & VT_ARRAY:
        base = vt & ~VT_ARRAY
        if count > len(buf):
            raise BCapCodecError(f"array of {count} elements cannot fit in {len(buf)} bytes")
        if base == VT_UI1:
            if off + count > len(buf):
                raise BCapCodecError("byte array is truncated")
            return bytes(buf[off:off + count]), off + count
        out = []
        for _ in range(count):
            if base == VT_VARIANT:
                v, off = decode_variant(buf, off)
            else:
                v, off = _unpack_scalar(base, buf, off)
            out.append(v)
        return out, off
    if count != 1:
        raise BCapCodecError(f"scalar VARIANT with element count {count}")
    return _unpack_scalar(vt, buf, off)


@dataclass
class Packet:
    serial: int
    code: int  # function id in a request, HRESULT in a reply
    args: list[Any]
    reserved: int = 0


def encode_packet(p: Packet) -> bytes:
    body = bytearray()
    for a in p.args:
        v = encode_variant(a)
        body += struct.pack("<I", len(v)) + v
    length = HEADER.size + len(body) + 1
    head = HEADER.pack(SOH, length, p.serial & 0xFFFF, p.reserved & 0xFFFF, p.code, len(p.args))
    return head + bytes(body) + bytes([EOT])


def decode_packet(buf: bytes) -> Packet:
    if len(buf) < MIN_PACKET:
        raise BCapCodecError(f"packet of {len(buf)} bytes is shorter than the 16-byte minimum")
    soh, length, serial, reserved, code, argc = HEADER.unpack_from(buf, 0)
    if soh != SOH or buf[-1] != EOT:
        raise BCapCodecError("packet does not start with SOH 0x01 and end with EOT 0x04")
    if length != len(buf):
        raise BCapCodecError(f"length field says {length} bytes, packet has {len(buf)}")
    off = HEADER.size
    args = []
    end = len(buf) - 1
    for i in range(argc):
        if off + 4 > end:
            raise BCapCodecError(f"argument {i} of {argc} is missing")
        (n,) = struct.unpack_from("<I", buf, off)
        off += 4
        if off + n > end:
            raise BCapCodecError(f"argument {i} says {n} bytes, runs past EOT")
        v, used = decode_variant(buf[off:off + n], 0)
        if used != n:
            raise BCapCodecError(f"argument {i}: length {n} but VARIANT used {used}")
        args.append(v)
        off += n
    if off != end:
        raise BCapCodecError(f"{end - off} stray bytes before EOT")
    return Packet(serial=serial, code=code, args=args, reserved=reserved)


async def read_packet(reader: asyncio.StreamReader) -> bytes:
    """One whole packet from a stream, skipping garbage before SOH (as DENSO's receiver does)."""
    while True:
        b = await reader.readexactly(1)
        if b[0] == SOH:
            break
    raw_len = await reader.readexactly(4)
    (length,) = struct.unpack("<I", raw_len)
    if not MIN_PACKET <= length <= MAX_PACKET:
        raise BCapCodecError(f"packet length {length} out of range")
    rest = await reader.readexactly(length - 5)
    return b"\x01" + raw_len + rest


class BCapError(DeviceError):
    """The controller answered a b-CAP call with a failure HRESULT."""


class BCapClient:
    """One TCP b-CAP connection. Calls are strictly request → reply (the protocol has no
    multiplexing), so they are serialised by a lock; a dropped link raises DeviceError and
    leaves the client closed until :meth:`connect` is called again.

    ``recv_timeout`` bounds the silence between two packets of one call (S_EXECUTING
    keep-alives count); ``call_timeout`` bounds a whole call unless the call passes its own."""

    def __init__(self, host: str, port: int, connect_timeout: float, call_timeout: float,
                 device: str = "arm", recv_timeout: float | None = None) -> None:
        self.host, self.port = host, port
        self.connect_timeout, self.call_timeout = connect_timeout, call_timeout
        self.recv_timeout = call_timeout if recv_timeout is None else recv_timeout
        self.device = device
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._serial = 1
        self._lock = asyncio.Lock()
        self.keepalives = 0  # S_EXECUTING packets seen (the controller's WDT at work)

    @property
    def connected(self) -> bool:
        return self._writer is not None and not self._writer.is_closing()

    async def connect(self) -> None:
        await self.close()
        try:
            self._reader, self._writer = await aio.wait_for(
                asyncio.open_connection(self.host, self.port), self.connect_timeout)
        except (TimeoutError, OSError) as err:
            raise DeviceError(
                f"cannot reach the Denso controller at {self.host}:{self.port} ({err or 'timeout'})"
                "; check the cable, the controller's IP and that b-CAP is enabled on port "
                f"{self.port}", device=self.device, host=self.host, port=self.port,
                reason="unreachable") from err
        self._serial = 1

    async def close(self) -> None:
        w, self._writer, self._reader = self._writer, None, None
        if w is not None:
            w.close()
            with contextlib.suppress(TimeoutError, OSError, ConnectionError):
                await aio.wait_for(w.wait_closed(), 1.0)

    def _lost(self, function: str, err: BaseException | str) -> DeviceError:
        if self._writer is not None:
            self._writer.close()
        self._writer = self._reader = None
        return DeviceError(
            f"connection to the Denso controller lost during {function} ({err}); check the "
            "controller and the network, then start the arm again (it reconnects)",
            device=self.device, function=function, reason="connection lost")

    async def call(self, func_id: int, args: list[Any], timeout: float | None = None) -> Any:
        """Send one request; return the first return value (or None). Raises BCapError with
        ``hresult`` and ``function`` on a failure HRESULT, DeviceTimeout on no answer
        (``timeout`` is this call's whole deadline; silence is bounded by ``recv_timeout``)."""
        name = FUNCTION_NAMES.get(func_id, f"function {func_id}")
        label = name if func_id != ID_ROBOT_EXECUTE and func_id != ID_CONTROLLER_EXECUTE \
            else f"{name}({args[1]!r})"
        deadline = self.call_timeout if timeout is None else timeout
        async with self._lock:
            if self._reader is None or self._writer is None:
                raise DeviceError(f"not connected to the Denso controller (calling {label}); "
                                  "start the arm first", device=self.device, function=label,
                                  reason="not connected")
            serial = self._serial
            self._serial = 1 if serial >= 0xFFFF else serial + 1
            try:
                data = encode_packet(Packet(serial=serial, code=func_id, args=args))
            except BCapCodecError as err:
                raise DeviceError(f"cannot encode {label}: {err}", device=self.device,
                                  function=label) from err
            try:
                self._writer.write(data)
                await self._writer.drain()
                reply = await self._await_reply(serial, label, deadline)
            except (asyncio.IncompleteReadError, ConnectionError, OSError) as err:
                raise self._lost(label, err or "closed") from err
            except BCapCodecError as err:
                raise self._lost(label, f"malformed reply: {err}") from err
        if failed(reply.code):
            raise BCapError(f"{label} failed with HRESULT {hresult_hex(reply.code)}",
                            device=self.device, function=label, hresult=reply.code,
                            code=hresult_hex(reply.code))
        return reply.args[0] if reply.args else None

    async def _await_reply(self, serial: int, label: str, deadline: float) -> Packet:
        assert self._reader is not None
        loop = asyncio.get_running_loop()
        end = loop.time() + deadline
        heard = 0  # keep-alives during this call
        while True:
            left = end - loop.time()
            wait = min(self.recv_timeout, left)
            try:
                pkt = decode_packet(await aio.wait_for(read_packet(self._reader),
                                                           max(wait, 0.0)))
            except TimeoutError as exc:
                # The reply may still come and would be mistaken for the next one: drop the link.
                self._lost(label, "no reply")
                if wait < self.recv_timeout:
                    state = ("still executing" if heard else
                             "no reply and no keep-alive")
                    raise DeviceTimeout(
                        f"Denso controller did not finish {label} within {deadline:.1f} s "
                        f"({state}); check the teach pendant for what holds it, then start the "
                        "arm again", device=self.device, function=label,
                        reason="timeout") from exc
                raise DeviceTimeout(
                    f"Denso controller sent nothing for {self.recv_timeout:.2f} s during "
                    f"{label} (it sends a keep-alive every WDT ms while it works); check it "
                    "is running and not overloaded, then start the arm again",
                    device=self.device, function=label, reason="timeout") from exc
            if pkt.serial != serial:
                continue  # a late reply to an earlier call: never mistake it for ours
            if pkt.code == S_EXECUTING:
                self.keepalives += 1
                heard += 1
                continue
            return pkt
