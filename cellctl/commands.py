"""Operator commands over zenoh: ``cell/<id>/ctl/{start,stop,abort,status,reset}/<identity>``.

Each verb is both a queryable (typed JSON reply) and a subscriber (a plain put is obeyed too,
for plant systems that only publish). Every outcome is published as JSON on
``cell/<id>/ctl/events`` and recorded in the MCAP log with its sender. A command that makes no
sense in the current state is answered ``ok: false, error: "CommandRefused"`` with the reason.

Who sent it. Zenoh does not tell a queryable its querier's user name, so the key carries it:
an operator sends ``verb`` on ``cell/<id>/ctl/<verb>/<its zenoh user name>``, and the cell's
access control (cellctl.security.acl) lets each user reach only the keys ending in its own name
(a wildcard key is never allowed). When the supervisor's bus enforces access control, the last
chunk is therefore the *authenticated* identity: that is the recorded ``sender``
(``authenticated: true``), and whatever the caller says about itself (attachment
``{"sender": ...}`` or plain text, else the payload's ``sender``) is kept apart as
``claimed_sender``. On a bus that authenticates nobody (development) both are the claim
(``authenticated: false``); the bare ``cell/<id>/ctl/<verb>`` is served there too.
A key with a wildcard (``cell/<id>/ctl/*``) is refused: a command names its verb literally.

Request payload (optional): JSON ``{"cycles": N, "sender": "..."}``.

Zenoh callbacks only hand the query/sample to the event loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import zenoh

from cellctl.core import log as cell_log
from cellctl.core.bus import PRIO_CONTROL, publisher
from cellctl.core.errors import CellError, CommandRefused, DeviceTimeout, WireError
from cellctl.core.keys import CTL_VERBS, Keys

MAX_PAYLOAD = 4096  # bytes: a command is a few fields; anything bigger is not one of ours


@dataclass
class CommandReply:
    ok: bool
    verb: str
    state: str  # after the command
    state_before: str = ""
    message: str = ""
    error: str = ""  # CellError class name when refused or failed
    sender: str = "unknown"  # the authenticated identity; the claim when nobody authenticates
    via: str = "query"  # "query" | "put"
    claimed_sender: str = ""  # what the caller said it was (never trusted)
    authenticated: bool = False  # sender is a zenoh identity the bus's ACL vouched for
    status: dict[str, Any] | None = None
    stamp: float = field(default_factory=time.time)

    def to_json(self) -> bytes:
        return json.dumps(asdict(self), default=str).encode()

    @classmethod
    def from_json(cls, data: bytes) -> CommandReply:
        try:
            d = json.loads(data)
            return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})
        except (ValueError, TypeError, AttributeError) as err:  # AttributeError: not an object
            raise WireError(f"malformed command reply: {err}") from err


def parse_request(payload: bytes | None) -> dict[str, Any]:
    if not payload:
        return {}
    if len(payload) > MAX_PAYLOAD:
        raise WireError(f"command payload of {len(payload)} bytes is too large")
    try:
        d = json.loads(payload)
    except ValueError as err:
        raise WireError(f"command payload is not JSON: {err}; send {{\"cycles\": N}} or "
                        "nothing") from err
    if not isinstance(d, dict):
        raise WireError("command payload must be a JSON object")
    unknown = set(d) - {"cycles", "sender"}
    if unknown:
        raise WireError(f"unknown command field(s) {sorted(unknown)}; known: cycles, sender")
    cycles = d.get("cycles")
    if cycles is not None and (not isinstance(cycles, int) or isinstance(cycles, bool)
                               or cycles < 1):
        raise WireError(f"cycles must be a positive integer, got {cycles!r}")
    return d


def sender_of(attachment: Any, request: dict[str, Any], source_info: Any) -> str:
    if attachment is not None:
        with contextlib.suppress(Exception):
            raw = attachment.to_bytes() if hasattr(attachment, "to_bytes") else bytes(attachment)
            text = raw.decode("utf-8", "replace").strip()
            if text.startswith("{"):
                with contextlib.suppress(ValueError):
                    s = json.loads(text).get("sender")
                    if s:
                        return str(s)[:128]
            elif text:
                return text[:128]
    if request.get("sender"):
        return str(request["sender"])[:128]
    if source_info is not None:
        with contextlib.suppress(Exception):
            sid = source_info.source_id
            if sid is not None:
                return f"zid:{sid.zid}"
    return "unknown"


_NOT_LITERAL = set("*$?#")


def identity_of(key: str, keys: Keys, verb: str) -> str | None:
    """The identity chunk of a command key (None for the bare ``ctl/<verb>``); CommandRefused
    for a key that is not literal or not one of the two shapes."""
    bare = keys.ctl(verb)
    if key == bare:
        return None
    rest = key[len(bare) + 1:] if key.startswith(bare + "/") else ""
    if not rest or "/" in rest or _NOT_LITERAL & set(key):
        raise CommandRefused(f"{key!r} is not a command key: send {verb} on {bare}/<your zenoh "
                             "user name>, literally (no wildcard)", verb=verb, state="?")
    return rest


class CommandServer:
    """Serves the ctl verbs of one supervisor.

    ``authenticated``: the session's access control vouches for the identity chunk of the
    keys (default: whether the supervisor's ``[bus]`` enables zenoh access control)."""

    def __init__(self, session: zenoh.Session, supervisor: Any,
                 loop: asyncio.AbstractEventLoop | None = None,
                 authenticated: bool | None = None) -> None:
        self.session = session
        self.sup = supervisor
        self.keys: Keys = supervisor.keys
        if authenticated is None:
            bus = getattr(getattr(supervisor, "config", None), "bus", None)
            authenticated = bool(bus is not None and bus.access_control())
        self.authenticated = authenticated
        self.loop = loop or asyncio.get_running_loop()
        self._declared: list[Any] = []
        self._tasks: set[asyncio.Task[None]] = set()
        self._lock = asyncio.Lock()  # one command at a time, in arrival order
        self._events = publisher(session, self.keys.ctl_events, PRIO_CONTROL)
        self._log = cell_log.get("cellctl.commands", cell=self.keys.cell_id)
        for verb in CTL_VERBS:
            for key in (self.keys.ctl(verb), self.keys.ctl_any(verb)):
                self._declared.append(session.declare_queryable(
                    key, self._callback(verb, "query"), complete=True))
                self._declared.append(session.declare_subscriber(
                    key, self._callback(verb, "put")))
        supervisor.event_hooks.append(self._publish_event)

    def _callback(self, verb: str, via: str) -> Any:
        def cb(obj: Any) -> None:  # zenoh thread: hand off only
            self._hand_off(verb, obj, via)
        return cb

    # zenoh thread: hand off only
    def _hand_off(self, verb: str, obj: Any, via: str) -> None:
        with contextlib.suppress(RuntimeError):
            self.loop.call_soon_threadsafe(self._spawn, verb, obj, via)

    def _spawn(self, verb: str, obj: Any, via: str) -> None:
        task = self.loop.create_task(self._serve(verb, obj, via))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _serve(self, verb: str, obj: Any, via: str) -> None:
        if via == "put" and obj.kind != zenoh.SampleKind.PUT:
            return
        payload = obj.payload.to_bytes() if obj.payload is not None else None
        reply = await self.handle(verb, payload, attachment=obj.attachment,
                                  source_info=getattr(obj, "source_info", None), via=via,
                                  key=str(obj.key_expr))
        if via == "query":
            await asyncio.to_thread(self._reply, obj, reply.to_json())

    @staticmethod
    def _reply(q: zenoh.Query, data: bytes) -> None:
        try:
            q.reply(q.key_expr, data)  # replies take the query's priority
        finally:
            with contextlib.suppress(Exception):
                q.drop()

    async def handle(self, verb: str, payload: bytes | None, *, attachment: Any = None,
                     source_info: Any = None, via: str = "query", key: str | None = None
                     ) -> CommandReply:
        """Run one command; never raises (a refusal or failure is an ok=false reply).
        start/stop/reset run one at a time; abort and status never wait behind them (an abort
        must not queue behind a start that is resetting the arm)."""
        lock = self._lock if verb in ("start", "stop", "reset") else contextlib.nullcontext()
        async with lock:
            before = self.sup.state
            sender, claim, authenticated = "unknown", "", False
            try:
                ident = identity_of(key, self.keys, verb) if key is not None else None
                req = parse_request(payload)
                claim = sender_of(attachment, req, source_info)
                if claim == "unknown" and ident is not None:
                    claim = ident
                authenticated = self.authenticated and ident is not None
                sender = ident if authenticated and ident is not None else claim
                if self.authenticated and not authenticated:
                    raise CommandRefused(f"{verb} came without an authenticated identity; "
                                         f"send it on {self.keys.ctl(verb)}/<your user name>",
                                         verb=verb, state=before)
                if verb == "status":
                    reply = CommandReply(True, verb, before, before, "status", sender=sender,
                                         via=via, status=self.sup.status())
                else:
                    if verb == "start":
                        after = await self.sup.start(cycles=req.get("cycles"), sender=sender)
                    else:
                        after = await getattr(self.sup, verb)(sender=sender)
                    reply = CommandReply(True, verb, after, before, f"{verb} accepted",
                                         sender=sender, via=via)
            except CellError as err:
                reply = CommandReply(False, verb, self.sup.state, before, err.message,
                                     error=type(err).__name__, sender=sender, via=via)
            except Exception as err:  # a bug must still answer, not leave the caller hanging
                self._log.exception("command_failed", verb=verb)
                reply = CommandReply(False, verb, self.sup.state, before,
                                     f"internal error: {type(err).__name__}: {err}",
                                     error="CellError", sender=sender, via=via)
        reply.claimed_sender, reply.authenticated = claim, authenticated
        level = "info" if reply.ok else "warning"
        getattr(self._log, level)("command", verb=verb, ok=reply.ok, sender=reply.sender,
                                  claimed_sender=claim, authenticated=authenticated,
                                  via=via, state_before=before, state=reply.state,
                                  reason=reply.message, cycle=self._cycle())
        rec = getattr(self.sup, "recorder", None)
        if rec is not None:
            rec.command(verb, reply.sender, via, reply.ok, reply.message, before, reply.state,
                        claimed_sender=claim, authenticated=authenticated)
        event = {"kind": "command", **asdict(reply)}
        if verb != "status":
            event.pop("status", None)
        self._publish_event(event)
        return reply

    def _cycle(self) -> int | None:
        c = getattr(self.sup, "cycle", None)
        return c.number if c is not None else None

    def _publish_event(self, event: dict[str, Any]) -> None:
        try:
            self._events.put(json.dumps({"cell_id": self.keys.cell_id, **event},
                                        default=str).encode())
        except Exception as err:  # events are best effort; the command itself stands
            self._log.warning("event_publish_failed", error=str(err))

    def close(self) -> None:
        with contextlib.suppress(ValueError):
            self.sup.event_hooks.remove(self._publish_event)
        for d in self._declared:
            with contextlib.suppress(Exception):
                d.undeclare()
        with contextlib.suppress(Exception):
            self._events.undeclare()
        self._declared.clear()


# ---------------------------------------------------------------- client side

def _attachment(sender: str) -> bytes:
    return json.dumps({"sender": sender}).encode()


def request_payload(cycles: int | None = None) -> bytes | None:
    return json.dumps({"cycles": cycles}).encode() if cycles is not None else None


def command_key(cell_id: str, verb: str, identity: str | None) -> str:
    """Where ``verb`` goes when sent as zenoh user ``identity`` (None: a bus without auth)."""
    if verb not in CTL_VERBS:
        raise CommandRefused(f"unknown verb {verb!r}; known: {', '.join(CTL_VERBS)}",
                             verb=verb, state="?")
    keys = Keys(cell_id)
    return keys.ctl(verb) if identity is None else keys.ctl_as(verb, identity)


def query_command(session: zenoh.Session, cell_id: str, verb: str, *,
                  cycles: int | None = None, sender: str = "cellctl-cli",
                  timeout: float = 5.0, identity: str | None = None) -> CommandReply:
    """Blocking: ask a cell's supervisor as zenoh user ``identity`` (the session's bus user;
    None on a bus without authentication); ``sender`` is only a claim. Raises DeviceTimeout
    when no supervisor answers (or the bus's access control drops the query)."""
    key = command_key(cell_id, verb, identity)
    replies = session.get(key, payload=request_payload(cycles), attachment=_attachment(sender),
                          timeout=timeout, priority=PRIO_CONTROL,
                          congestion_control=zenoh.CongestionControl.BLOCK)
    for r in replies:
        if r.ok is not None:
            return CommandReply.from_json(r.ok.payload.to_bytes())
    raise DeviceTimeout(f"no supervisor of cell {cell_id!r} answered {key} within "
                        f"{timeout:.1f} s; is cellctl running for that cell and is --connect "
                        "pointing at its bus?", device="supervisor", key=key)


def put_command(session: zenoh.Session, cell_id: str, verb: str, *, cycles: int | None = None,
                sender: str = "plant", identity: str | None = None) -> None:
    """Fire-and-forget, as a plant system that only publishes would do."""
    session.put(command_key(cell_id, verb, identity), request_payload(cycles) or b"",
                attachment=_attachment(sender), priority=PRIO_CONTROL)
