"""``cellctl doctor [--config FILE]``: what the person commissioning a cell checks, in one table.

- config: every problem at once — each section is built on its own and, when it fails, each of
  its fields alone, so two typos in two sections (or one section) are two rows;
- bus: the secrets the config names (readable, private, not a placeholder — the same checks a
  node makes when it opens its session, ``BusConfig.resolved``), every endpoint reachable, and a
  zenoh session to the cell opened with the doctor's identity (credentials accepted);
- devices: each device's presence token and its first message (arm state, tactile sample, a
  depth frame — decoded and checked);
- model: the artifact's checksums (``policies.artifact.read_model``), the expected checksum,
  how many demonstrations it learned from, and the versions it was trained with;
- recordings: the directory writable, and free space for a shift at the bytes per cycle its
  recordings measure;
- clock: the kernel's clock synchronised (NTP), since recordings and logs carry wall time.

Each row is OK, PROBLEM (with what to do) or SKIP (could not be checked here, and why). The exit
code is 1 when any row is a problem. The doctor's bus identity is the operator CLI's:
``$CELLCTL_BUS_USER`` and ``$CELLCTL_BUS_PASSWORD_FILE`` (a viewer identity sees presence and
streams; the camera's capture needs ``cellctl-teach@<cell>``).
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import ctypes.util
import dataclasses
import json
import os
import shutil
import socket
import sys
import time
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cellctl.core import aio
from cellctl.core.errors import CellError, ConfigError

OK, PROBLEM, SKIP = "OK", "PROBLEM", "SKIP"
# sections some module of cellctl reads; anything else at the top level is a typo
KNOWN_SECTIONS = ("cell", "bus", "arm", "hand", "camera", "supervisor", "layout", "recorder",
                  "policy", "teach", "live", "teleop", "sim", "doctor")
DEFAULT_BYTES_PER_CYCLE = 1_000_000  # no recording yet: about two zstd depth frames + streams


@dataclass
class Check:
    area: str
    what: str
    status: str
    detail: str = ""
    todo: str = ""


@dataclass
class DoctorSettings:
    """``[doctor]``: what "enough" means for this cell."""

    # a shift the recording disk must hold (h)
    shift_hours: float = 8.0
    # cycle time assumed when no recording measures it (s)
    cycle_seconds: float = 15.0
    # wait this long for each device's first message (s)
    timeout: float = 5.0

    def __post_init__(self) -> None:
        for name, lo, hi in (("shift_hours", 0.01, 1e6), ("cycle_seconds", 0.1, 3600.0),
                             ("timeout", 0.1, 120.0)):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not lo <= v <= hi:
                raise ConfigError(f"doctor.{name} must be a number in [{lo}, {hi}], got {v!r}",
                                  field=f"doctor.{name}")


# ---------------------------------------------------------------------- config

def _field_errors(build: Callable[[dict[str, Any]], Any], data: Any, section: str
                  ) -> list[ConfigError]:
    """Every error of one section, not only the first: build it, and while the error names one
    of the section's own fields, set that field aside (its default stands in) and build again.
    An error about a field the section does not give is a consequence of setting one aside,
    and ends the search."""
    errs: list[ConfigError] = []
    rest = dict(data) if isinstance(data, dict) else data
    while True:
        try:
            build(rest)
            return errs
        except ConfigError as err:
            errs.append(err)
            field = str(err.context.get("field", ""))
            key = field.split(".", 1)[1] if field.startswith(section + ".") else field
            key = key.split(".", 1)[0]
            if not isinstance(rest, dict) or key not in rest:
                return errs
            rest = {k: v for k, v in rest.items() if k != key}


def _sections() -> dict[str, Callable[[Any], Any]]:
    from cellctl.core import config as cfgmod
    from cellctl.core.bus import BusConfig
    from cellctl.live import load_live_settings
    from cellctl.settings import _SECTIONS
    from cellctl.teach import load_teach_settings
    from cellctl.teleop.settings import load_teleop_settings

    out: dict[str, Callable[[Any], Any]] = {
        "cell": lambda d: cfgmod.build(cfgmod.CellSection, d, "cell"),
        "bus": lambda d: cfgmod.build(BusConfig, d, "bus"),
        "teach": lambda d: load_teach_settings({"teach": d}),
        "live": lambda d: load_live_settings({"live": d}),
        "teleop": lambda d: load_teleop_settings({"teleop": d}),
        "doctor": lambda d: cfgmod.build(DoctorSettings, d, "doctor"),
        "sim": _sim_section,
    }
    for name, cls in _SECTIONS.items():
        out[name] = (lambda c, n: lambda d: cfgmod.build(c, d, n))(cls, name)
    for dev in ("arm", "hand", "camera"):
        out[dev] = (lambda n: lambda d: _device_section(n, d))(dev)
    return out


def _sim_section(data: Any) -> Any:
    from drivers.sim.config import WorldConfig

    if not isinstance(data, dict):
        raise ConfigError("[sim] must be a table", field="sim")
    try:
        return WorldConfig.from_dict(dict(data))
    except ConfigError as err:
        f = str(err.context.get("field", ""))
        if f and not f.startswith("sim."):
            err.context["field"] = f"sim.{f}"
        raise


def _device_section(dev: str, data: Any) -> Any:
    from cellctl.core import config as cfgmod
    from drivers.cli import check_backend

    sect = cfgmod._device(data, dev)
    check_backend(dev, sect.backend)
    return sect


def check_config(path: Path) -> tuple[list[Check], Any]:
    """Rows for the config, and the Config when it loads as a whole (else None)."""
    from cellctl.core import config as cfgmod

    rows: list[Check] = []
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as err:
        return [Check("config", str(path), PROBLEM, f"cannot read it: {err.strerror}",
                      "give the cell's TOML config (systemd: /etc/cellctl/cell.toml)")], None
    except tomllib.TOMLDecodeError as err:
        return [Check("config", str(path), PROBLEM, f"not valid TOML: {err}",
                      "fix the syntax at that line")], None
    builders = _sections()
    for name in raw:
        if name not in KNOWN_SECTIONS:
            rows.append(Check("config", f"[{name}]", PROBLEM, "unknown section",
                              f"known: {', '.join(KNOWN_SECTIONS)} (a typo?)"))
    for name, data in raw.items():
        if name in builders:
            for bad in _field_errors(builders[name], data, name):
                rows.append(Check("config", str(bad.context.get("field", name)), PROBLEM,
                                  bad.message, "fix this field (see systemd/cell.example.toml)"))
    cfg = None
    try:  # the rest of the checks run whenever the cell could start on this config
        cfg = cfgmod.load(path)
        from cellctl.settings import load_settings

        load_settings(cfg)
    except CellError as err:
        if not rows:
            rows.append(Check("config", str(path), PROBLEM, err.message, "fix it"))
        cfg = None
    if not rows and cfg is not None:
        rows.append(Check("config", str(path), OK, f"cell {cfg.cell.cell_id}, "
                          f"{len(raw)} sections valid"))
    return rows, cfg


# ---------------------------------------------------------------------- bus

def _credentials_here(bus: Any) -> bool:
    names = [bus.password_file, bus.users_file, bus.tls_private_key]
    relative = [n for n in names if n and not Path(n).is_absolute()]
    return not relative or "CREDENTIALS_DIRECTORY" in os.environ


def _host_port(ep: str) -> tuple[str, int] | None:
    proto, _, rest = ep.partition("/")
    if proto not in ("tcp", "tls", "quic", "udp"):
        return None
    rest = rest.split("#", 1)[0]
    host, _, port = rest.rpartition(":")
    host = host.strip("[]")
    try:
        return host, int(port)
    except ValueError:
        return None


def _local(ep: str) -> str:
    return ep.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")


def doctor_bus(cfg: Any, connect: list[str] | None) -> Any:
    """The doctor's own session: a client of the cell (its listening endpoints on this PC, else
    where the cell connects), as the identity in $CELLCTL_BUS_USER (never the cell's own)."""
    from cellctl.core.bus import BusConfig

    eps = list(connect or []) or [_local(e) for e in cfg.bus.listen] or list(cfg.bus.connect)
    return BusConfig(mode="client", connect=eps,
                     user=os.environ.get("CELLCTL_BUS_USER") or None,
                     password=os.environ.get("CELLCTL_BUS_PASSWORD") or None,
                     password_file=os.environ.get("CELLCTL_BUS_PASSWORD_FILE") or None)


def check_bus_config(cfg: Any, connect: list[str] | None) -> list[Check]:
    rows: list[Check] = []
    bus = cfg.bus
    if _credentials_here(bus):
        try:
            bus.resolved()
            rows.append(Check("bus", "secrets", OK, "password, users file and keys readable, "
                              "private, not placeholders" if bus.user or bus.users_file
                              else "none configured (no authentication)"))
        except CellError as err:
            rows.append(Check("bus", str(err.context.get("field", "secrets")), PROBLEM,
                              err.message, "fix the secret file (cellctl bus secrets)"))
    else:
        rows.append(Check("bus", "secrets", SKIP, "they are systemd credential names and "
                          "$CREDENTIALS_DIRECTORY is not set here",
                          "run the doctor under the unit's credentials: systemd-run -P "
                          "-p LoadCredential=… cellctl doctor, or give absolute paths"))
    eps = list(connect or []) or [_local(e) for e in bus.listen] + list(bus.connect)
    for ep in eps:
        hp = _host_port(ep)
        if hp is None:
            rows.append(Check("bus", ep, SKIP, "not a TCP/TLS endpoint"))
            continue
        try:
            with socket.create_connection(hp, timeout=2.0):
                pass
            rows.append(Check("bus", ep, OK, "reachable"))
        except OSError as err:
            todo = ("start the cell (systemctl start cellctl, or `cellctl sim --listen …` for "
                    "the sim) or fix the endpoint" if ep in [_local(e) for e in bus.listen]
                    else "check the address, the network and the peer there")
            rows.append(Check("bus", ep, PROBLEM, f"not reachable: {err.strerror or err}",
                              todo))
    return rows


@contextlib.contextmanager
def _session(cfg: Any, connect: list[str] | None, rows: list[Check]) -> Iterator[Any]:
    from cellctl.core.bus import open_session

    try:
        bus = doctor_bus(cfg, connect)
    except ConfigError as err:
        rows.append(Check("bus", "credentials", PROBLEM if "CELLCTL" in err.message else SKIP,
                          f"no session: {err.message}", "give the cell's endpoint (--connect "
                          "or [bus] listen/connect); the doctor's identity comes from "
                          "CELLCTL_BUS_USER / CELLCTL_BUS_PASSWORD_FILE"))
        yield None
        return
    if cfg.bus.zenoh_config and bus.user is None:
        rows.append(Check("bus", "credentials", SKIP, "this bus authenticates and the doctor "
                          "has no identity", "set CELLCTL_BUS_USER and "
                          "CELLCTL_BUS_PASSWORD_FILE to an identity of this cell "
                          f"(e.g. dashboard@{cfg.cell.cell_id})"))
        yield None
        return
    try:
        with open_session(bus) as session:
            who = bus.user or "anonymous (no authentication)"
            rows.append(Check("bus", "credentials", OK, f"session open to {', '.join(bus.connect)}"
                              f" as {who}"))
            yield session
            return
    except CellError as err:
        rows.append(Check("bus", "credentials", PROBLEM, f"no zenoh session to "
                          f"{', '.join(bus.connect)}: {err.message}",
                          "check the cell runs there and the doctor's identity (user, "
                          "password) is in its users file"))
    yield None


async def check_devices(session: Any, cfg: Any, timeout: float) -> list[Check]:
    import numpy as np

    from cellctl.core.bus import Inbox, Liveliness
    from cellctl.core.keys import DEVICES, Keys
    from drivers.clients import CameraClient
    from drivers.messages import ArmState, TactileSample

    keys = Keys(cfg.cell.cell_id)
    rows: list[Check] = []
    watch = Liveliness(session, keys.alive_all)
    subs = {"arm": Inbox(session, keys.topic("arm", "state"), maxsize=4),
            "hand": Inbox(session, keys.topic("hand", "tactile"), maxsize=4)}
    present: set[str] = set()
    loop = asyncio.get_running_loop()
    try:
        end = loop.time() + min(timeout, 3.0)
        while set(DEVICES) - present and loop.time() < end:
            with contextlib.suppress(TimeoutError):
                key, alive = await aio.wait_for(watch.queue.get(), end - loop.time())
                dev = keys.device_of(key)
                if dev and alive:
                    present.add(dev)
        for dev in DEVICES:
            if dev not in present:
                rows.append(Check("devices", dev, PROBLEM, f"no presence token {keys.alive(dev)}",
                                  f"start its driver (systemctl start cellctl-driver@{dev}, or "
                                  "`cellctl sim`) and check it connects to this cell"))
                continue
            try:
                if dev == "camera":
                    frame = await CameraClient(session, keys, deadline=timeout).capture(
                        color=False)
                    d = np.asarray(frame.depth)
                    valid = float(np.mean(d > 0))
                    detail = f"present; depth frame {d.shape[1]}×{d.shape[0]}, {valid:.0%} valid"
                    ok = valid > 0.5
                else:
                    sample = await aio.wait_for(subs[dev].get(), timeout)
                    data = sample.payload.to_bytes()
                    if dev == "arm":
                        st = ArmState.decode(data)
                        detail = (f"present; state at {np.round(st.position, 1).tolist()} mm"
                                  f"{', FAULT ' + st.fault if st.fault else ''}")
                        ok = not st.fault
                    else:
                        ts = TactileSample.decode(data)
                        p = np.asarray(ts.pressure)
                        detail = f"present; tactile {p.shape[0]}×{p.shape[1]} sensors"
                        ok = p.shape[0] == 3
                rows.append(Check("devices", dev, OK if ok else PROBLEM, detail,
                                  "" if ok else "look at the device (fault, lens, wiring)"))
            except (TimeoutError, CellError) as err:
                why = getattr(err, "message", "") or f"no message within {timeout:.0f} s"
                rows.append(Check("devices", dev, PROBLEM, f"present but {why}",
                                  "check the device's own connection (its node runs but its "
                                  "hardware does not answer), or the doctor's identity may "
                                  "not ask it (camera: run as cellctl-teach@<cell>)"))
    finally:
        watch.undeclare()
        for inbox in subs.values():
            inbox.undeclare()
    return rows


# ---------------------------------------------------------------------- model

def check_model(cfg: Any) -> list[Check]:
    from cellctl.settings import load_settings
    from policies.artifact import read_model

    settings = load_settings(cfg)
    model = settings.policy.model
    if not model:
        return [Check("model", "[policy] model", PROBLEM, "no model configured",
                      "train one (cellctl train DEMOS.csv --out MODEL) and set [policy] model")]
    try:
        _, meta, report, checksum = read_model(model)
    except CellError as err:
        return [Check("model", model, PROBLEM, err.message, "retrain or re-copy the model")]
    rows = [Check("model", "checksums", OK, f"{checksum[:16]}… (every file matches)")]
    want = settings.policy.checksum
    if want and want != checksum:
        rows.append(Check("model", "[policy] checksum", PROBLEM, f"the config expects "
                          f"{want[:16]}…, the model is {checksum[:16]}…",
                          "deploy the intended model or update [policy] checksum"))
    n, kept = report.get("n_demos"), report.get("n_kept")
    rows.append(Check("model", "demonstrations", OK if isinstance(n, int) and n > 0 else PROBLEM,
                      f"trained on {n} demonstrations, {kept} kept by the consistency filter",
                      "" if isinstance(n, int) and n > 0 else "retrain: the report is damaged"))
    trained = meta.get("versions") or report.get("versions") or {}
    from policies.train import versions as now_versions

    here = now_versions()
    off = [f"{k} {trained.get(k)} → {here.get(k)}" for k in ("numpy", "scikit-learn")
           if trained.get(k) and here.get(k)
           and str(trained[k]).split(".")[:2] != str(here[k]).split(".")[:2]]
    rows.append(Check("model", "versions", PROBLEM if off else OK,
                      "; ".join(off) if off else "trained with "
                      + ", ".join(f"{k} {v}" for k, v in sorted(trained.items())),
                      "retrain with this installation (predictions are computed by cellctl, "
                      "but a changed numeric library is worth a fresh model)" if off else ""))
    return rows


# ---------------------------------------------------------------------- recordings

def _measured_per_cycle(d: Path) -> tuple[float, float] | None:
    """(bytes per cycle, seconds per cycle) over this directory's recordings, or None."""
    from mcap.reader import make_reader

    total_b, cycles, wall = 0, 0, 0.0
    for p in sorted(d.glob("*.mcap"))[-20:]:
        try:
            with open(p, "rb") as f:
                s = make_reader(f).get_summary()
        except Exception:  # an unindexed or foreign file: not a measurement
            continue
        if s is None or s.statistics is None:
            continue
        n = sum(c for cid, c in s.statistics.channel_message_counts.items()
                if s.channels[cid].topic == "/cell/cycle")
        if n:
            total_b += p.stat().st_size
            cycles += n
            wall += (s.statistics.message_end_time - s.statistics.message_start_time) / 1e9
    return (total_b / cycles, wall / cycles) if cycles else None


def check_recordings(cfg: Any, ds: DoctorSettings) -> list[Check]:
    from cellctl.settings import load_settings
    from cellctl.supervisor import recording_dir

    settings = load_settings(cfg)
    if not settings.recorder.enabled:
        return [Check("recordings", "[recorder]", SKIP, "recording is off")]
    d = Path(recording_dir(cfg, settings))
    try:
        d.mkdir(parents=True, exist_ok=True)
        probe = d / f".doctor-{os.getpid()}"
        probe.write_bytes(b"x")
        probe.unlink()
    except OSError as err:
        return [Check("recordings", str(d), PROBLEM, f"not writable: {err.strerror or err}",
                      "create it for the cell's user (StateDirectory=cellctl) or set "
                      "[recorder] directory")]
    free = shutil.disk_usage(d).free
    measured = _measured_per_cycle(d)
    per_b, per_s = measured or (DEFAULT_BYTES_PER_CYCLE, ds.cycle_seconds)
    per_s = per_s or ds.cycle_seconds
    cycles = ds.shift_hours * 3600.0 / max(per_s, 0.1)
    need = per_b * cycles
    basis = (f"{per_b / 1e6:.2f} MB and {per_s:.1f} s per cycle measured on its recordings"
             if measured else f"~{per_b / 1e6:.1f} MB per cycle assumed (no recording yet)")
    ok = free >= need
    return [Check("recordings", str(d), OK, "writable"),
            Check("recordings", "free space", OK if ok else PROBLEM,
                  f"{free / 1e9:.1f} GB free; a {ds.shift_hours:g} h shift needs "
                  f"{need / 1e9:.1f} GB ({basis})",
                  "" if ok else "free space, move [recorder] directory to a bigger disk, or "
                  "rotate old recordings off the cell PC")]


# ---------------------------------------------------------------------- clock

class _Timex(ctypes.Structure):
    _fields_ = [("modes", ctypes.c_uint), ("offset", ctypes.c_long), ("freq", ctypes.c_long),
                ("maxerror", ctypes.c_long), ("esterror", ctypes.c_long),
                ("status", ctypes.c_int), ("constant", ctypes.c_long),
                ("precision", ctypes.c_long), ("tolerance", ctypes.c_long),
                ("time_sec", ctypes.c_long), ("time_usec", ctypes.c_long),
                ("tick", ctypes.c_long), ("ppsfreq", ctypes.c_long), ("jitter", ctypes.c_long),
                ("shift", ctypes.c_int), ("stabil", ctypes.c_long), ("jitcnt", ctypes.c_long),
                ("calcnt", ctypes.c_long), ("errcnt", ctypes.c_long), ("stbcnt", ctypes.c_long),
                ("tai", ctypes.c_int), ("_pad", ctypes.c_int * 11)]


TIME_ERROR = 5  # adjtimex(2): the clock is not synchronised


def clock_state() -> tuple[int, float] | None:
    """adjtimex(2) read-only: (clock state, estimated error s), or None where unavailable."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        tx = _Timex()
        state = int(libc.adjtimex(ctypes.byref(tx)))
    except (OSError, AttributeError):
        return None
    if state < 0:
        return None
    return state, tx.esterror / 1e6


def check_clock() -> list[Check]:
    year = time.gmtime().tm_year
    if year < 2024:
        return [Check("clock", "wall clock", PROBLEM, f"the year is {year}",
                      "set the clock (timedatectl set-ntp true)")]
    st = clock_state()
    if st is None:
        return [Check("clock", "synchronisation", SKIP, "adjtimex is not available here")]
    state, err = st
    if state == TIME_ERROR:
        return [Check("clock", "synchronisation", PROBLEM, "the kernel's clock is not "
                      "synchronised (adjtimex TIME_ERROR)",
                      "enable NTP (timedatectl set-ntp true, or chrony) so recordings and "
                      "logs of the plant's cells line up")]
    return [Check("clock", "synchronisation", OK, f"synchronised (estimated error "
                  f"{err * 1e3:.1f} ms)")]


# ---------------------------------------------------------------------- all

async def run_doctor(config: Path, connect: list[str] | None = None) -> list[Check]:
    rows, cfg = check_config(config)
    if cfg is None:
        rows.append(Check("bus", "bus, devices, model, recordings", SKIP,
                          "the cell cannot start on this config", "fix the config rows first"))
        return rows + check_clock()
    ds = DoctorSettings()
    if "doctor" in cfg.extra:
        from cellctl.core.config import build

        with contextlib.suppress(ConfigError):  # already a config row
            ds = build(DoctorSettings, cfg.extra["doctor"], "doctor")
    rows += check_bus_config(cfg, connect)
    with _session(cfg, connect, rows) as session:
        if session is not None:
            rows += await check_devices(session, cfg, ds.timeout)
        else:
            rows.append(Check("devices", "arm, hand, camera", SKIP, "no session to the cell"))
    rows += check_model(cfg)
    rows += check_recordings(cfg, ds)
    rows += check_clock()
    return rows


def table(rows: list[Check], rich: bool) -> str:
    if rich:
        from rich.console import Console
        from rich.table import Table

        t = Table(show_lines=False)
        for col in ("area", "check", "status", "detail", "what to do"):
            t.add_column(col, overflow="fold")
        style = {OK: "green", PROBLEM: "bold red", SKIP: "yellow"}
        for r in rows:
            t.add_row(r.area, r.what, f"[{style[r.status]}]{r.status}[/]", r.detail, r.todo)
        console = Console(width=shutil.get_terminal_size((160, 40)).columns, record=True)
        with console.capture() as cap:
            console.print(t)
        return cap.get()
    lines = []
    for r in rows:
        line = f"{r.status:<8} {r.area:<10} {r.what}: {r.detail}"
        if r.todo and r.status != OK:
            line += f"\n{'':19}→ {r.todo}"
        lines.append(line)
    return "\n".join(lines)


def register(app: Any) -> None:
    import typer

    @app.command("doctor")
    def doctor(config: Path = typer.Option(Path("/etc/cellctl/cell.toml"), "--config",
                                           help="the cell's TOML config"),
               connect: list[str] | None = typer.Option(None, "--connect", help="reach the "
                                                        "cell here instead (repeatable)"),
               as_json: bool = typer.Option(False, "--json", help="the rows as JSON")) -> None:
        """Check a cell before it goes live: config (every problem at once), bus, devices,
        model, recording space, clock. Exit code 1 when anything is a problem."""
        from cellctl.core import log as cell_log
        from cellctl.core.progress import interactive

        cell_log.configure(level="error")
        rows = asyncio.run(run_doctor(config, connect))
        if as_json:
            typer.echo(json.dumps([dataclasses.asdict(r) for r in rows], indent=2))
        else:
            typer.echo(table(rows, rich=interactive()))
            n = sum(r.status == PROBLEM for r in rows)
            typer.echo(f"{n} problem{'s' if n != 1 else ''}" if n else "no problem found")
        if any(r.status == PROBLEM for r in rows):
            raise typer.Exit(1)
