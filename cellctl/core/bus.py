"""The zenoh bus: session configuration, asyncio hand-off, typed queries and replies.

Rules this module enforces for everyone:
- sessions use explicit endpoints, multicast and gossip scouting off unless config turns them on;
- secrets (passwords, private keys) come from files or systemd credentials, are refused when
  weak or readable by others, and never appear in a repr (``BusConfig.redacted()`` for records);
- zenoh callbacks only hand off: ``loop.call_soon_threadsafe(queue.put_nowait, ...)`` — they
  never block and never call zenoh (they run on zenoh's threads);
- fast streams and commands go out at a higher zenoh priority than bulk images.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import os
import re
import socket
import stat
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import zenoh

from cellctl.core import aio, errors
from cellctl.core.errors import CellError, ConfigError, DeviceError, DeviceTimeout, WireError
from cellctl.core.wire import ErrorReply, Message, decode

# Priorities: tactile and commands ahead of images (docs/architecture.md, "priorities"). Since
# zenoh 1.10 a reply travels at its query's priority: query bulk data at PRIO_BULK.
PRIO_CONTROL = zenoh.Priority.REAL_TIME
PRIO_FAST = zenoh.Priority.INTERACTIVE_HIGH
PRIO_STATE = zenoh.Priority.DATA_HIGH
PRIO_BULK = zenoh.Priority.DATA_LOW

M = TypeVar("M", bound=Message)
ZENOH_TIMEOUT = b"Timeout"  # the error reply zenoh itself gives a query nobody answered in time


# Passwords a shipped example or a careless install leaves in place: a node refuses to start on
# one of them (or on anything shorter than MIN_PASSWORD), naming the field, never the value.
DEFAULT_PASSWORDS = frozenset({"change-me", "change-me-too", "changeme", "password", "secret",
                               "zenoh", "admin", "cellctl", "test", "1234"})
MIN_PASSWORD = 12
# a zenoh user name is also the last chunk of the operator's command key
# (cell/<id>/ctl/<verb>/<user>), so it must be a plain key chunk
_USER = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._@-]{0,127}$")
CREDENTIALS_ENV = "CREDENTIALS_DIRECTORY"  # set by systemd for units with LoadCredential=


def weak_password(password: str) -> str | None:
    """Why ``password`` must not be used, or None."""
    p = password.strip()
    if p.lower() in DEFAULT_PASSWORDS or "change-me" in p.lower() or "changeme" in p.lower():
        return "is a shipped placeholder"
    if len(p) < MIN_PASSWORD:
        return f"is shorter than {MIN_PASSWORD} characters"
    return None


def secret_path(name: str, field_name: str) -> Path:
    """A secret file: absolute, or a systemd credential name (LoadCredential=) looked up in
    $CREDENTIALS_DIRECTORY. Refused if group or others may read it."""
    p = Path(name)
    if not p.is_absolute():
        creds = os.environ.get(CREDENTIALS_ENV)
        if creds is None:
            raise ConfigError(f"{field_name} = {name!r} is a credential name but "
                              f"${CREDENTIALS_ENV} is not set; give an absolute path, or run "
                              "under systemd with LoadCredential=" + name + ":<file>",
                              field=field_name)
        p = Path(creds) / name
    try:
        st = p.stat()
    except OSError as err:
        raise ConfigError(f"cannot read {field_name} {p}: {err.strerror}", field=field_name,
                          path=str(p)) from err
    if st.st_mode & 0o077:
        raise ConfigError(f"{field_name} {p} may be read by group or others (mode "
                          f"{stat.S_IMODE(st.st_mode):04o}); chmod 600 it, or hand it to the "
                          "unit with LoadCredential=", field=field_name, path=str(p))
    return p


def read_secret(name: str, field_name: str) -> str:
    p = secret_path(name, field_name)
    try:
        lines = p.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read {field_name} {p}: {err}", field=field_name,
                          path=str(p)) from err
    value = lines[0].strip() if lines else ""
    if not value:
        raise ConfigError(f"{field_name} {p} is empty; put the secret on its first line",
                          field=field_name, path=str(p))
    return value


def check_users_file(path: Path, field_name: str) -> list[str]:
    """The user names of a zenoh usrpwd dictionary (``user:password`` per line); a malformed
    line or a weak password is a ConfigError naming the line and the user, not the password."""
    users: list[str] = []
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read {field_name} {path}: {err}", field=field_name,
                          path=str(path)) from err
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        user, sep, password = line.partition(":")
        user = user.strip()
        if not sep or not _USER.match(user):
            raise ConfigError(f"{field_name} {path} line {n} is not 'user:password' with a "
                              "plain user name", field=field_name, path=str(path), line=n)
        why = weak_password(password)
        if why:
            raise ConfigError(f"{field_name} {path} line {n}: the password of {user!r} {why}; "
                              f"set a generated one (e.g. `openssl rand -base64 24`)",
                              field=field_name, path=str(path), line=n)
        users.append(user)
    if not users:
        raise ConfigError(f"{field_name} {path} holds no user", field=field_name,
                          path=str(path))
    return users


@dataclass
class BusConfig:
    # zenoh mode: "peer" for the session others connect to, "client" for a node that reaches
    # the cell only through it (a client never links to anyone else: no way around its ACL)
    mode: str = "peer"
    # endpoints this session listens on, e.g. ["tcp/127.0.0.1:7447"]; empty = none
    listen: list[str] = field(default_factory=list)
    # endpoints to connect to (a router or the cell's main peer)
    connect: list[str] = field(default_factory=list)
    # multicast scouting finds peers by itself; off by default so cells never cross by accident
    multicast_scouting: bool = False
    # gossip scouting tells peers each other's addresses and they then connect directly, around
    # the access control of the session they met through, and cells on one router merge
    # (docs/architecture.md, pitfalls): off unless a plant's topology needs it
    gossip: bool = False
    # this session's identity for user/password authentication (production: one per node)
    user: str | None = None
    # its password: prefer password_file; never printed (repr) nor recorded
    password: str | None = field(default=None, repr=False)
    # file whose first line is the password; a bare name is a systemd credential
    # (LoadCredential=NAME:/etc/cellctl/secrets/...) read from $CREDENTIALS_DIRECTORY
    password_file: str | None = None
    # the usrpwd dictionary a listening session checks connecting identities against
    # (user:password per line); path or credential name, as password_file
    users_file: str | None = None
    # path to a zenoh JSON5 config merged first (access control), overridden by the fields here
    zenoh_config: str | None = None
    # mutual TLS (tls/ endpoints): the CA that signed every node's certificate, this node's
    # certificate (its common name is its identity in the ACL) and key (path or credential)
    tls_root_ca: str | None = None
    tls_certificate: str | None = None
    tls_private_key: str | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ConfigError(f"bus.mode must be peer, client or router, got {self.mode!r}",
                              field="bus.mode")
        for name in ("listen", "connect"):
            eps = getattr(self, name)
            if not isinstance(eps, list) or not all(isinstance(e, str) and "/" in e
                                                    for e in eps):
                raise ConfigError(f"bus.{name} must be a list of endpoints like "
                                  "'tcp/127.0.0.1:7447'", field=f"bus.{name}")
        for name in ("multicast_scouting", "gossip"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"bus.{name} must be true or false", field=f"bus.{name}")
        if self.user is None and (self.password is not None or self.password_file is not None):
            raise ConfigError("bus.password (or bus.password_file) needs bus.user",
                              field="bus.user")
        if self.user is not None and self.password is None and self.password_file is None:
            raise ConfigError("bus.user needs bus.password_file (or bus.password)",
                              field="bus.password_file")
        if self.user is not None and not (isinstance(self.user, str)
                                          and _USER.match(self.user)):
            raise ConfigError(f"bus.user {self.user!r} must be a plain name (letters, digits, "
                              "'.', '_', '@', '-'): it is also a key chunk", field="bus.user")
        if self.password is not None:
            self._check_password(str(self.password))
        tls = (self.tls_root_ca, self.tls_certificate, self.tls_private_key)
        if any(t is not None for t in tls) and not all(t is not None for t in tls):
            raise ConfigError("bus.tls_root_ca, bus.tls_certificate and bus.tls_private_key "
                              "go together (mutual TLS needs all three)",
                              field="bus.tls_certificate")
        if any(e.startswith(("tls/", "quic/")) for e in self.listen + self.connect) \
                and self.tls_certificate is None:
            raise ConfigError("tls/ endpoints need bus.tls_root_ca, bus.tls_certificate and "
                              "bus.tls_private_key", field="bus.tls_certificate")
        if self.mode == "client" and not self.connect:
            raise ConfigError("bus.mode = 'client' needs bus.connect endpoints",
                              field="bus.connect")

    def _check_password(self, password: str) -> None:
        why = weak_password(password)
        if why:
            raise ConfigError(f"the bus password of {self.user!r} {why}; refusing to start on "
                              "it: set a generated one (e.g. `openssl rand -base64 24`) in "
                              "bus.password_file", field="bus.password")

    def resolved(self) -> BusConfig:
        """This config with its secrets read now: the password from ``password_file``, the
        users dictionary and TLS key as checked absolute paths (credential names resolve in
        *this* process's $CREDENTIALS_DIRECTORY). Done when a session opens, so a node that
        only loads the cell's TOML never touches another identity's secrets."""
        password = self.password
        if self.password_file is not None:
            from_file = read_secret(self.password_file, "bus.password_file")
            if password is not None and password != from_file:
                raise ConfigError("give bus.password or bus.password_file, not both",
                                  field="bus.password_file")
            password = from_file
            self._check_password(password)
        users = self.users_file
        if users is not None:
            path = secret_path(users, "bus.users_file")
            check_users_file(path, "bus.users_file")
            users = str(path)
        key = self.tls_private_key
        if key is not None:
            key = str(secret_path(key, "bus.tls_private_key"))
        return dataclasses.replace(self, password=password, password_file=None,
                                   users_file=users, tls_private_key=key)

    def to_zenoh(self) -> zenoh.Config:
        self = self.resolved()
        if self.zenoh_config:
            try:
                conf = zenoh.Config.from_file(self.zenoh_config)
            except Exception as err:  # zenoh raises its own ZError
                raise ConfigError(f"cannot load bus.zenoh_config {self.zenoh_config}: {err}",
                                  field="bus.zenoh_config") from err
        else:
            conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        conf.insert_json5("scouting/gossip/enabled", json.dumps(self.gossip))
        conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        if self.user is not None:
            conf.insert_json5("transport/auth/usrpwd/user", json.dumps(self.user))
            conf.insert_json5("transport/auth/usrpwd/password", json.dumps(self.password))
        if self.users_file is not None:
            conf.insert_json5("transport/auth/usrpwd/dictionary_file",
                              json.dumps(self.users_file))
        if self.tls_certificate is not None:
            cert = str(self.tls_certificate)
            key = str(self.tls_private_key)
            tls = {"root_ca_certificate": str(self.tls_root_ca),
                   "listen_certificate": cert, "listen_private_key": key,
                   "connect_certificate": cert, "connect_private_key": key,
                   # client certificates required on every TLS link, server names checked
                   "enable_mtls": True, "verify_name_on_connect": True}
            for k, v in tls.items():
                conf.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
        return conf

    def access_control(self) -> bool:
        """True when this session enforces zenoh access control (bus.zenoh_config enables it)
        over authenticated links: the identities it sees are then vouched for."""
        if not self.zenoh_config:
            return False
        try:
            conf = zenoh.Config.from_file(self.zenoh_config)
            return bool(json.loads(conf.get_json("access_control/enabled")))
        except Exception:  # no such key, or an unreadable file (to_zenoh names that)
            return False

    def redacted(self) -> dict[str, Any]:
        """The fields as a dict with the password masked (for recordings and logs)."""
        d = dataclasses.asdict(self)
        d["password"] = "***" if self.password is not None else None
        return d


def free_port() -> int:
    """A free TCP port on loopback (for tests and the embedded default cell)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_pair(port: int | None = None) -> tuple[BusConfig, BusConfig]:
    """A listening and a connecting config on loopback."""
    port = port or free_port()
    ep = f"tcp/127.0.0.1:{port}"
    return BusConfig(listen=[ep]), BusConfig(connect=[ep])


@contextlib.contextmanager
def open_session(cfg: BusConfig) -> Iterator[zenoh.Session]:
    try:
        session = zenoh.open(cfg.to_zenoh())
    except Exception as err:
        raise DeviceError(f"cannot open a zenoh session ({err}); check bus.listen/bus.connect "
                          "endpoints and that the port is free", device="bus") from err
    with session:
        yield session


class Inbox:
    """Subscriber whose callback hands samples to an asyncio queue, nothing else.

    ``maxsize`` bounds memory: when the consumer falls behind, the oldest sample is dropped
    (for state streams the newest matters) and ``dropped`` counts it.
    """

    def __init__(self, session: zenoh.Session, key: str, maxsize: int = 256,
                 loop: asyncio.AbstractEventLoop | None = None) -> None:
        self.loop = loop or asyncio.get_running_loop()
        self.queue: asyncio.Queue[zenoh.Sample] = asyncio.Queue(maxsize=maxsize)
        self.dropped = 0
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:  # zenoh thread: hand off only
        with contextlib.suppress(RuntimeError):  # loop closed during shutdown
            self.loop.call_soon_threadsafe(self._put, sample)

    def _put(self, sample: zenoh.Sample) -> None:
        if self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(sample)

    async def get(self) -> zenoh.Sample:
        return await self.queue.get()

    def undeclare(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()

    async def __aiter__(self) -> AsyncIterator[zenoh.Sample]:
        while True:
            yield await self.queue.get()


def decode_sample(sample: zenoh.Sample, cls: type[M]) -> M:
    return cls.decode(sample.payload.to_bytes())


def error_from_reply(reply_payload: bytes, device: str) -> CellError:
    """Turn an ErrorReply (or garbage) into the matching CellError subclass."""
    try:
        msg = decode(reply_payload)
    except WireError as err:
        return DeviceError(f"{device} replied with an undecodable error: {err}", device=device)
    if not isinstance(msg, ErrorReply):
        return DeviceError(f"{device} replied with an unexpected {type(msg).__name__}",
                           device=device)
    cls = getattr(errors, msg.error, None)
    if not (isinstance(cls, type) and issubclass(cls, CellError)):
        cls = DeviceError
    ctx = {k: v for k, v in msg.context.items() if k != "device"}
    return cls(msg.message, device=device, **ctx)


async def query(session: zenoh.Session, key: str, request: Message | None, reply_type: type[M],
                *, timeout: float, device: str,
                priority: zenoh.Priority = PRIO_CONTROL,
                attachment: bytes | None = None) -> M:
    """One request → one typed reply, with a deadline.

    Non-blocking: the reply callback (a zenoh thread) only hands the first reply to a future on
    the loop, so any number of queries can be in flight without tying up threads.
    Raises DeviceTimeout when nobody answers in time, the translated CellError when the device
    answers with an error reply (zenoh's ``reply_err``: an ErrorReply), WireError when the reply
    is malformed.
    """
    payload = request.encode() if request is not None else None
    loop = asyncio.get_running_loop()
    fut: asyncio.Future[tuple[str, bytes] | None] = loop.create_future()

    def _settle(value: tuple[str, bytes] | None) -> None:
        if not fut.done():
            fut.set_result(value)

    def _on_reply(reply: zenoh.Reply) -> None:  # zenoh thread: hand off only
        got: tuple[str, bytes] | None
        if reply.ok is not None:
            got = ("ok", reply.ok.payload.to_bytes())
        elif reply.err is not None:
            data = reply.err.payload.to_bytes()
            # zenoh's own error reply when the query's timeout passes unanswered: a timeout,
            # not an (undecodable) answer of the device
            got = None if data == ZENOH_TIMEOUT else ("err", data)
        else:
            return
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(_settle, got)

    def _on_done() -> None:  # zenoh thread: all replies in (or timed out)
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(_settle, None)

    kwargs: dict[str, Any] = {}
    if attachment is not None:
        kwargs["attachment"] = attachment
    session.get(key, zenoh.handlers.Callback(_on_reply, _on_done), payload=payload,
                timeout=timeout, priority=priority,
                congestion_control=zenoh.CongestionControl.BLOCK, **kwargs)
    try:
        got = await aio.wait_for(fut, timeout + 1.0)
    except TimeoutError:
        got = None
    if got is None:
        raise DeviceTimeout(f"{device} did not answer {key} within {timeout:.1f} s; is its "
                            "driver running and connected to this cell?", device=device, key=key)
    kind, data = got
    if kind == "err":
        raise error_from_reply(data, device)
    return reply_type.decode(data)


Handler = Callable[[bytes | None], Awaitable[Message]]


class Service:
    """A queryable whose handler is a coroutine on the event loop.

    The zenoh callback only hands the query to the loop; the loop runs the handler and replies.
    A handler raising CellError answers with zenoh's error reply (``reply_err``) carrying a typed
    ErrorReply; a bad payload (WireError) too, and a bug as a DeviceError. Query objects are
    kept alive until replied (zenoh finalises a query when it is dropped).
    """

    def __init__(self, session: zenoh.Session, key: str, handler: Handler, *, device: str,
                 loop: asyncio.AbstractEventLoop | None = None, complete: bool = True) -> None:
        self.loop = loop or asyncio.get_running_loop()
        self.key = key
        self.device = device
        self.handler = handler
        self._tasks: set[asyncio.Task[None]] = set()
        self._q = session.declare_queryable(key, self._on_query, complete=complete)

    def _on_query(self, q: zenoh.Query) -> None:  # zenoh thread: hand off only
        with contextlib.suppress(RuntimeError):
            self.loop.call_soon_threadsafe(self._spawn, q)

    def _spawn(self, q: zenoh.Query) -> None:
        task = self.loop.create_task(self._serve(q))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _serve(self, q: zenoh.Query) -> None:
        payload = q.payload.to_bytes() if q.payload is not None else None
        ok = False
        try:
            out = (await self.handler(payload)).encode()
            ok = True
        except CellError as err:
            out = ErrorReply(type(err).__name__, err.message,
                             {k: v for k, v in err.to_dict().items()
                              if k not in ("error", "message")}).encode()
        except Exception as err:  # a bug must still answer, not leave the caller hanging
            out = ErrorReply("DeviceError", f"{self.device} failed handling {self.key}: "
                             f"{type(err).__name__}: {err}", {}).encode()
        self._reply(q, out, ok)  # non-blocking send; no thread needed

    def _reply(self, q: zenoh.Query, out: bytes, ok: bool) -> None:
        try:
            if ok:
                q.reply(q.key_expr, out)
            else:
                q.reply_err(out)
        finally:
            with contextlib.suppress(Exception):
                q.drop()

    def undeclare(self) -> None:
        with contextlib.suppress(Exception):
            self._q.undeclare()


class Liveliness:
    """Watch liveliness tokens under a key; hand changes to the loop as (key, alive) pairs."""

    def __init__(self, session: zenoh.Session, key: str,
                 loop: asyncio.AbstractEventLoop | None = None) -> None:
        self.loop = loop or asyncio.get_running_loop()
        self.queue: asyncio.Queue[tuple[str, bool]] = asyncio.Queue()
        self._sub = session.liveliness().declare_subscriber(key, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:  # zenoh thread: hand off only
        alive = sample.kind == zenoh.SampleKind.PUT
        with contextlib.suppress(RuntimeError):
            self.loop.call_soon_threadsafe(self.queue.put_nowait, (str(sample.key_expr), alive))

    def undeclare(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()


def publisher(session: zenoh.Session, key: str, priority: zenoh.Priority,
              drop_when_congested: bool = True) -> Any:
    return session.declare_publisher(
        key, priority=priority,
        congestion_control=(zenoh.CongestionControl.DROP if drop_when_congested
                            else zenoh.CongestionControl.BLOCK),
    )
