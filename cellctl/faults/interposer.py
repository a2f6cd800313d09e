"""A zenoh-level interposer between the supervisor and the driver nodes.

The supervisor's session and the drivers' sessions live on two separate loopback zenoh
networks: the *driver side* (the devices' hub, ``cellctl.faults.simhost``) and the *supervisor
side* (the supervisor's listening session). The interposer holds one session on each and is the
only path between them. It relays, for the cell's three devices:

- publications, driver side → supervisor side (arm state, tactile, close results, depth), with
  their priority, congestion control, encoding and attachment;
- queries, supervisor side → driver side (the devices' verbs), and every reply (ok or error)
  back to the query it answers;
- liveliness tokens: a device's token present on the driver side is declared on the supervisor
  side, and withdrawn when it goes.

:class:`Rule` s mangle what matches a key expression: ``drop``, ``delay``, ``duplicate``,
``reorder``, ``corrupt`` and ``partition`` (everything of those keys stops in both directions;
their tokens are withdrawn after the partition's ``lease``, as a peer that falls silent is
declared dead when its lease expires). A rule takes effect at once, ``after`` seconds, or when
the supervisor enters a state (``at_state``, seen on ``ctl/events``), lasts ``duration`` seconds
(or until removed) and touches at most ``count`` messages. A dropped query is held unanswered
(the caller waits for its own deadline, as for a reply that never comes), not refused.

Zenoh callbacks only hand off to the event loop (``loop.call_soon_threadsafe``); every decision
and every send happens on the loop. The interposer measures what it adds itself: the time from a
message's arrival (zenoh's callback) to its send, per plane (``stats``), so a scenario's verdict
can be told apart from the interposer's own delay.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from cellctl.core import log
from cellctl.core.bus import PRIO_BULK, PRIO_CONTROL
from cellctl.core.errors import ConfigError
from cellctl.core.keys import DEVICES, Keys

ACTIONS = ("drop", "delay", "duplicate", "reorder", "corrupt", "partition")
PLANES = ("pub", "query", "reply", "token", "any")
FORWARD_TIMEOUT = 60.0  # s a forwarded query may wait for the device (the caller's own
# deadline is shorter; zenoh does not tell a queryable what it is)
HELD_FOR = 60.0  # s an unanswered (dropped) query is held before it is let go


@dataclass
class Rule:
    """One fault on the path. See the module docstring for the actions."""

    # key expression of the messages it applies to, e.g. "cell/c1/hand/tactile" or
    # "cell/c1/arm/**"
    key: str
    # drop | delay | duplicate | reorder | corrupt | partition
    action: str
    # which messages of those keys: pub | query | reply | token | any
    plane: str = "any"
    # share of the matching messages it affects (random, from the interposer's seed)
    p: float = 1.0
    # delay: seconds each message is held; reorder: the longest a message is held
    delay: float = 0.3
    # duplicate: copies of each message sent
    copies: int = 2
    # reorder: messages gathered and released in reverse order
    window: int = 3
    # corrupt: bits flipped per message
    bits: int = 8
    # partition: seconds until the tokens of its keys are withdrawn (None: never)
    lease: float | None = 0.0
    # takes effect when the supervisor next enters this state (None: when added)
    at_state: str | None = None
    # seconds after that it takes effect
    after: float = 0.0
    # seconds it lasts once in effect (None: until removed)
    duration: float | None = None
    # at most this many messages affected (None: no limit)
    count: int | None = None
    # a label for reports
    name: str = ""
    # set by the interposer
    started_at: float | None = field(default=None, compare=False)
    ended_at: float | None = field(default=None, compare=False)
    matched: int = field(default=0, compare=False)
    affected: int = field(default=0, compare=False)
    first_hit: float | None = field(default=None, compare=False)  # first message it touched

    def __post_init__(self) -> None:
        if self.action not in ACTIONS:
            raise ConfigError(f"rule action must be one of {ACTIONS}, got {self.action!r}",
                              field="action")
        if self.plane not in PLANES:
            raise ConfigError(f"rule plane must be one of {PLANES}, got {self.plane!r}",
                              field="plane")
        if not 0.0 <= self.p <= 1.0:
            raise ConfigError(f"rule p must be in [0, 1], got {self.p}", field="p")
        for name in ("delay", "after"):
            if getattr(self, name) < 0:
                raise ConfigError(f"rule {name} must be >= 0 s", field=name)
        if self.copies < 1 or self.window < 2 or self.bits < 1:
            raise ConfigError("rule copies >= 1, window >= 2 and bits >= 1", field="copies")
        try:
            self._ke = zenoh.KeyExpr(self.key)
        except Exception as err:  # zenoh's own error type
            raise ConfigError(f"rule key {self.key!r} is not a key expression: {err}",
                              field="key") from err
        self._armed = self.at_state is None
        self._buffer: list[Callable[[], None]] = []
        self._flush: asyncio.TimerHandle | None = None
        self.started = asyncio.Event()

    def label(self) -> str:
        return self.name or f"{self.action} {self.plane} {self.key}"

    def matches(self, plane: str, key: str) -> bool:
        if self.plane not in ("any", plane):
            return False
        try:
            return bool(self._ke.intersects(zenoh.KeyExpr(key)))
        except Exception:
            return False

    def active(self, now: float) -> bool:
        if self.started_at is None or now < self.started_at:
            return False
        if self.ended_at is not None and now >= self.ended_at:
            return False
        return self.count is None or self.affected < self.count

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.label(), "key": self.key, "action": self.action,
                "plane": self.plane, "matched": self.matched, "affected": self.affected}


@dataclass
class _Held:
    """A query from the supervisor side, kept alive until every forwarded copy is done and
    every reply to it is out."""

    query: Any
    key: str
    forwards: int = 0
    done: int = 0
    replies: int = 0
    pending: int = 0  # replies taken from the device and not yet sent on (delayed, held)
    dropped: bool = False


class Interposer:
    """Relays one cell's device traffic between two zenoh sessions, applying :class:`Rule` s.

    Use as ``async with Interposer(driver_session, supervisor_session, cell_id): ...``.
    """

    def __init__(self, driver: zenoh.Session, supervisor: zenoh.Session, cell_id: str, *,
                 seed: int = 0) -> None:
        self.d = driver
        self.s = supervisor
        self.keys = Keys(cell_id)
        self.rng = random.Random(seed)
        self.rules: list[Rule] = []
        self.loop: asyncio.AbstractEventLoop | None = None
        self._decl: list[Any] = []
        self._tokens: dict[str, Any] = {}  # supervisor-side tokens we hold, by key
        self._alive_d: set[str] = set()  # device tokens present on the driver side
        self._held: set[Any] = set()
        self._log = log.get("cellctl.faults.interposer", cell=cell_id)
        # what the interposer itself adds: arrival (zenoh callback) → send, s, per plane
        self.latency: dict[str, list[float]] = {p: [] for p in ("pub", "query", "reply")}
        self.counts: dict[str, int] = {p: 0 for p in ("pub", "query", "reply", "token")}
        self.state = ""  # the supervisor's state, as last announced on ctl/events
        self.state_listeners: list[Callable[[str, dict[str, Any]], None]] = []

    # ------------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> Interposer:
        self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        self.loop = asyncio.get_running_loop()
        k = self.keys
        for dev in DEVICES:
            self._decl.append(self.d.declare_subscriber(f"{k.root}/{dev}/**", self._on_pub))
            self._decl.append(self.s.declare_queryable(f"{k.root}/{dev}/cmd/**",
                                                       self._on_query, complete=True))
        self._decl.append(self.d.liveliness().declare_subscriber(
            k.alive_all, self._on_token, history=True))
        self._decl.append(self.s.declare_subscriber(k.ctl_events, self._on_event))

    def close(self) -> None:
        for d in self._decl:
            with contextlib.suppress(Exception):
                d.undeclare()
        self._decl.clear()
        for tok in self._tokens.values():
            with contextlib.suppress(Exception):
                tok.undeclare()
        self._tokens.clear()
        for q in list(self._held):
            with contextlib.suppress(Exception):
                q.drop()
        self._held.clear()
        for r in self.rules:
            if r._flush is not None:
                r._flush.cancel()

    # ------------------------------------------------------------------ rules
    def add(self, rule: Rule) -> Rule:
        """Put a rule on the path (it takes effect per its ``at_state``/``after``)."""
        self.rules.append(rule)
        if rule.at_state is None:
            self._arm(rule)
        return rule

    def remove(self, rule: Rule) -> None:
        if rule in self.rules:
            self._end(rule)
            self.rules.remove(rule)

    def clear(self) -> None:
        for r in list(self.rules):
            self.remove(r)

    def _arm(self, rule: Rule) -> None:
        assert self.loop is not None
        rule._armed = True
        if rule.after > 0:
            self.loop.call_later(rule.after, self._start, rule)
        else:  # now: before any message already handed to the loop is routed
            self._start(rule)

    def _start(self, rule: Rule) -> None:
        if rule not in self.rules or rule.started_at is not None:
            return
        assert self.loop is not None
        rule.started_at = time.monotonic()
        rule.started.set()
        self._log.info("rule_started", rule=rule.label(), state=self.state)
        if rule.duration is not None:
            self.loop.call_later(rule.duration, self._end, rule)
        if rule.action == "partition" and rule.plane in ("any", "token") \
                and rule.lease is not None:
            self.loop.call_later(rule.lease, self._sync_tokens)

    def _end(self, rule: Rule) -> None:
        if rule.ended_at is None:
            rule.ended_at = time.monotonic()
            self._log.info("rule_ended", rule=rule.label(), affected=rule.affected)
        self._release(rule)
        self._sync_tokens()

    def _rules(self, plane: str, key: str) -> list[Rule]:
        now = time.monotonic()
        out = []
        for r in self.rules:
            if r.matches(plane, key):
                r.matched += 1
                if r.active(now):
                    out.append(r)
        return out

    def _partitioned(self, key: str, now: float) -> bool:
        """A token of ``key`` is hidden from the supervisor side right now."""
        for r in self.rules:
            if (r.action == "partition" and r.plane in ("any", "token") and r.lease is not None
                    and r.started_at is not None and now >= r.started_at + r.lease
                    and (r.ended_at is None or now < r.ended_at) and r.matches("token", key)):
                return True
        return False

    # ------------------------------------------------------------------ the path
    def _route(self, plane: str, key: str, payload: bytes | None, send: Callable[[bytes | None],
               None], t_in: float) -> bool:
        """Apply the active rules to one message and send what is left (now or later).
        False when the message was dropped."""
        delay, copies = 0.0, 1
        for r in self._rules(plane, key):
            if r.action == "partition" and plane == "token":
                continue  # a partition hides tokens after its lease (_sync_tokens)
            if self.rng.random() >= r.p:
                continue
            r.affected += 1
            if r.first_hit is None:
                r.first_hit = time.monotonic()
            if r.action in ("drop", "partition"):
                return False
            if r.action == "corrupt":
                payload = corrupt(payload, r.bits, self.rng)
            elif r.action == "delay":
                delay += r.delay
            elif r.action == "duplicate":
                copies *= r.copies
            elif r.action == "reorder":  # the hold is the rule's, not the interposer's cost
                self._hold(r, functools.partial(self._send, plane, send, payload, copies,
                                                -1.0, 0.0))
                return True
        self._send(plane, send, payload, copies, t_in, delay)
        return True

    def _send(self, plane: str, send: Callable[[bytes | None], None], payload: bytes | None,
              copies: int, t_in: float, delay: float) -> None:
        if delay > 0:
            assert self.loop is not None
            self.loop.call_later(delay, self._send, plane, send, payload, copies, -1.0, 0.0)
            return
        for _ in range(copies):
            try:
                send(payload)
            except Exception as err:  # a closed session on the way out
                self._log.warning("relay_failed", plane=plane, error=str(err))
                return
        if t_in >= 0 and plane in self.latency:
            lat = self.latency[plane]
            if len(lat) < 200_000:
                lat.append(time.monotonic() - t_in)

    def _hold(self, rule: Rule, release: Callable[[], None]) -> None:
        assert self.loop is not None
        rule._buffer.append(release)
        if len(rule._buffer) >= rule.window:
            self._release(rule)
        elif rule._flush is None:
            rule._flush = self.loop.call_later(rule.delay, self._release, rule)

    def _release(self, rule: Rule) -> None:
        if rule._flush is not None:
            rule._flush.cancel()
            rule._flush = None
        held, rule._buffer = rule._buffer, []
        for release in reversed(held):
            release()

    # ------------------------------------------------------------------ publications
    def _on_pub(self, sample: zenoh.Sample) -> None:  # zenoh thread: hand off only
        item = (str(sample.key_expr), sample.payload.to_bytes(), sample.priority,
                sample.congestion_control, _attachment(sample), sample.encoding,
                time.monotonic())
        with contextlib.suppress(RuntimeError):
            assert self.loop is not None
            self.loop.call_soon_threadsafe(self._pub, item)

    def _pub(self, item: tuple[Any, ...]) -> None:
        key, payload, prio, cc, att, enc, t_in = item
        if "/cmd/" in key:  # a device's own reply travels as a reply, not here
            return
        self.counts["pub"] += 1

        def send(p: bytes | None) -> None:
            kw: dict[str, Any] = {"priority": prio, "congestion_control": cc,
                                  "encoding": enc}
            if att is not None:
                kw["attachment"] = att
            self.s.put(key, p if p is not None else b"", **kw)

        self._route("pub", key, payload, send, t_in)

    # ------------------------------------------------------------------ queries and replies
    def _on_query(self, query: zenoh.Query) -> None:  # zenoh thread: hand off only
        with contextlib.suppress(RuntimeError):
            assert self.loop is not None
            self.loop.call_soon_threadsafe(self._query, query, time.monotonic())

    def _query(self, query: zenoh.Query, t_in: float) -> None:
        key = str(query.key_expr)
        self.counts["query"] += 1
        held = _Held(query, key)
        self._held.add(query)
        payload = query.payload.to_bytes() if query.payload is not None else None
        att = _attachment(query)
        prio = PRIO_BULK if key.endswith("/camera/cmd/capture") else PRIO_CONTROL

        def on_reply(reply: zenoh.Reply) -> None:  # zenoh thread
            self._on_reply(held, reply)

        def on_done() -> None:  # zenoh thread
            self._on_done(held)

        def forward(p: bytes | None) -> None:
            held.forwards += 1
            kw: dict[str, Any] = {"payload": p, "timeout": FORWARD_TIMEOUT, "priority": prio,
                                  "congestion_control": zenoh.CongestionControl.BLOCK}
            if att is not None:
                kw["attachment"] = att
            self.d.get(key, zenoh.handlers.Callback(on_reply, on_done), **kw)

        if not self._route("query", key, payload, forward, t_in):
            held.dropped = True
            assert self.loop is not None
            self.loop.call_later(HELD_FOR, self._let_go, held)

    def _on_reply(self, held: _Held, reply: zenoh.Reply) -> None:  # zenoh thread: hand off
        if reply.ok is not None:
            got = ("ok", str(reply.ok.key_expr), reply.ok.payload.to_bytes())
        elif reply.err is not None:
            got = ("err", "", reply.err.payload.to_bytes())
        else:
            return
        with contextlib.suppress(RuntimeError):
            assert self.loop is not None
            self.loop.call_soon_threadsafe(self._reply, held, got, time.monotonic())

    def _on_done(self, held: _Held) -> None:  # zenoh thread: hand off only
        with contextlib.suppress(RuntimeError):
            assert self.loop is not None
            self.loop.call_soon_threadsafe(self._forward_done, held)

    def _reply(self, held: _Held, got: tuple[str, str, bytes], t_in: float) -> None:
        kind, rkey, payload = got
        self.counts["reply"] += 1
        held.pending += 1
        first = [True]

        def send(p: bytes | None) -> None:
            if held.query not in self._held:
                return  # already let go
            data = p if p is not None else b""
            if kind == "ok":
                held.query.reply(rkey or held.key, data)
            else:
                held.query.reply_err(data)
            held.replies += 1
            if first[0]:  # copies of this reply go out in the same call
                first[0] = False
                self._sent(held)

        if not self._route("reply", held.key, payload, send, t_in):
            held.dropped = True
            self._sent(held)

    def _sent(self, held: _Held) -> None:
        held.pending -= 1
        if held.pending == 0 and held.done >= held.forwards:
            assert self.loop is not None
            self.loop.call_soon(self._finish, held)

    def _forward_done(self, held: _Held) -> None:
        held.done += 1
        if held.done >= held.forwards and held.pending == 0:
            self._finish(held)

    def _finish(self, held: _Held) -> None:
        """Every copy answered and every reply sent on: finalise the caller's query at once.
        The caller's zenoh delivers a reply only at its query's end (the default consolidation
        keeps the latest reply per key), so holding it would delay every command."""
        if held.done < held.forwards or held.pending:
            return
        if held.dropped and not held.replies:  # a reply that never comes: the caller waits
            assert self.loop is not None  # for its own deadline
            self.loop.call_later(HELD_FOR, self._let_go, held)
        else:
            self._let_go(held)

    def _let_go(self, held: _Held) -> None:
        if held.query in self._held:
            self._held.discard(held.query)
            with contextlib.suppress(Exception):
                held.query.drop()

    # ------------------------------------------------------------------ liveliness
    def _on_token(self, sample: zenoh.Sample) -> None:  # zenoh thread: hand off only
        alive = sample.kind == zenoh.SampleKind.PUT
        with contextlib.suppress(RuntimeError):
            assert self.loop is not None
            self.loop.call_soon_threadsafe(self._token, str(sample.key_expr), alive)

    def _token(self, key: str, alive: bool) -> None:
        if self.keys.device_of(key) not in DEVICES:
            return  # the world's and the fault control's tokens stay on the driver side
        self.counts["token"] += 1

        def send(_p: bytes | None) -> None:
            if alive:
                self._alive_d.add(key)
            else:
                self._alive_d.discard(key)
            self._sync_tokens()

        self._route("token", key, None, send, -1.0)

    def _sync_tokens(self) -> None:
        """Supervisor-side tokens = driver-side tokens not hidden by a partition."""
        now = time.monotonic()
        want = {k for k in self._alive_d if not self._partitioned(k, now)}
        for key in list(self._tokens):
            if key not in want:
                with contextlib.suppress(Exception):
                    self._tokens.pop(key).undeclare()
        for key in want - set(self._tokens):
            self._tokens[key] = self.s.liveliness().declare_token(key)

    # ------------------------------------------------------------------ the supervisor's state
    def _on_event(self, sample: zenoh.Sample) -> None:  # zenoh thread: hand off only
        data = sample.payload.to_bytes()
        with contextlib.suppress(RuntimeError):
            assert self.loop is not None
            self.loop.call_soon_threadsafe(self._event, data)

    def _event(self, data: bytes) -> None:
        try:
            ev = json.loads(data)
        except ValueError:
            return
        if not isinstance(ev, dict) or ev.get("kind") != "transition":
            return
        self.state = str(ev.get("target", ""))
        for r in self.rules:
            if not r._armed and r.at_state == self.state:
                self._arm(r)
        for listener in list(self.state_listeners):
            listener(self.state, ev)

    # ------------------------------------------------------------------ report
    def stats(self) -> dict[str, Any]:
        """Messages relayed per plane and the interposer's own latency (ms) per plane."""
        out: dict[str, Any] = {"counts": dict(self.counts)}
        for plane, lat in self.latency.items():
            if lat:
                s = sorted(lat)
                out[f"{plane}_ms"] = {"n": len(s), "p50": 1e3 * s[len(s) // 2],
                                      "p99": 1e3 * s[min(len(s) - 1, int(0.99 * len(s)))],
                                      "max": 1e3 * s[-1]}
        return out


def _attachment(obj: Any) -> bytes | None:
    att = getattr(obj, "attachment", None)
    if att is None:
        return None
    try:
        return bytes(att.to_bytes())
    except Exception:
        return None


def corrupt(payload: bytes | None, bits: int, rng: random.Random) -> bytes | None:
    """``payload`` with ``bits`` random bits flipped (a message mangled on its way)."""
    if not payload:
        return payload
    buf = bytearray(payload)
    for _ in range(bits):
        i = rng.randrange(len(buf) * 8)
        buf[i // 8] ^= 1 << (i % 8)
    return bytes(buf)


__all__ = ["ACTIONS", "PLANES", "Interposer", "Rule", "corrupt"]
