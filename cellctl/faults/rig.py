"""The test bed a scenario runs on: a cell brought up from processes, the interposer between
its halves, the monitor on the driver side, an operator on the supervisor side.

::

    driver side (loopback network D)              supervisor side (loopback network S)
    ┌──────────────────────────┐                  ┌──────────────────────────────────┐
    │ simhost process          │   ┌──────────┐   │ supervisor process               │
    │  world, arm/hand/camera  │◄──┤interposer├──►│  `cellctl run --config sup.toml` │
    │  nodes (a session each), │   └──────────┘   │  (recording, ctl verbs, events)  │
    │  fault control           │                  └──────────────────────────────────┘
    └──────────────────────────┘                        ▲ operator (start/stop/…, events)
          ▲ monitor (what the devices publish)

Both processes are started through ``cellctl.faults.child`` (they die with the harness). The
supervisor is the ``cellctl`` command itself; it is restarted with another configuration when a
scenario needs one (a lower ceiling, a tampered model), and signalled for the host faults.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import resource
import signal
import socket
import sys
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cellctl.commands import CommandReply, query_command
from cellctl.core import aio
from cellctl.core.bus import BusConfig, free_port, open_session
from cellctl.core.errors import CellError, DeviceError, DeviceTimeout
from cellctl.core.keys import Keys
from cellctl.faults.interposer import Interposer
from cellctl.faults.monitor import Monitor, Records, Timeline, run_of
from cellctl.faults.seams import FaultOrder, FaultReply
from cellctl.faults.simhost import CONTROL

RESTING = ("idle", "fault", "aborted")
# every supervisor of the rig runs with a wall clock that jumps back an hour on SIGUSR1
# (cellctl.faults.child): the jump scenario needs no restart, and every later scenario runs
# on the jumped clock
CLOCK_JUMP = ["--clock-jump", "-3600", "--clock-jump-on", "SIGUSR1"]


def toml_text(data: dict[str, Any]) -> str:
    """A config dict as TOML (tables of scalars and lists: all a cell config holds)."""
    lines: list[str] = []

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise TypeError(f"cannot write {type(v).__name__} to TOML")

    def table(prefix: str, d: dict[str, Any]) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if prefix and scalars:
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {value(v)}")
        if scalars:
            lines.append("")
        for k, v in d.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}" if prefix else k, v)

    table("", data)
    return "\n".join(lines) + "\n"


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out


async def wait_port(port: int, timeout: float, proc: Proc | None = None) -> None:
    end = time.monotonic() + timeout
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), 0.2).close()
            return
        except OSError:
            if proc is not None and proc.returncode is not None:
                raise DeviceError(f"{proc.name} exited with code {proc.returncode} before it "
                                  f"listened; see {proc.log}", device=proc.name) from None
            if time.monotonic() > end:
                raise DeviceTimeout(f"nothing listens on 127.0.0.1:{port} after {timeout:.0f} "
                                    "s", device="rig") from None
            await asyncio.sleep(0.1)


class Proc:
    """A child process of the harness (through ``cellctl.faults.child``), its output in a log."""

    def __init__(self, name: str, module: str, args: list[str], log: Path,
                 child_opts: list[str] | None = None) -> None:
        self.name = name
        self.module = module
        self.args = args
        self.log = log
        self.child_opts = child_opts or []
        self.proc: asyncio.subprocess.Process | None = None
        self.started_at = 0.0

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.returncode

    async def start(self) -> None:
        self.log.parent.mkdir(parents=True, exist_ok=True)
        out = open(self.log, "ab")  # noqa: SIM115 - the child holds it; closed below
        try:
            self.proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "cellctl.faults.child", *self.child_opts, "--",
                self.module, *self.args, stdout=out, stderr=asyncio.subprocess.STDOUT,
                stdin=asyncio.subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        finally:
            out.close()
        self.started_at = time.monotonic()

    def signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.returncode is None:
            self.proc.send_signal(sig)

    async def wait(self, timeout: float) -> int | None:
        if self.proc is None:
            return None
        with contextlib.suppress(TimeoutError):
            await aio.wait_for(self.proc.wait(), timeout)
        return self.proc.returncode

    async def stop(self, timeout: float = 15.0) -> int | None:
        """SIGTERM, then SIGKILL if it does not go."""
        if self.proc is None or self.proc.returncode is not None:
            return self.returncode
        self.signal(signal.SIGTERM)
        rc = await self.wait(timeout)
        if rc is None:
            self.signal(signal.SIGKILL)
            rc = await self.wait(5.0)
        return rc

    def limit_file_size(self, nbytes: int | None) -> None:
        """RLIMIT_FSIZE of the running process (unprivileged: it may only lower its hard limit,
        so only the soft one is set): a write past ``nbytes`` fails with EFBIG, as on a full
        disk. None lifts it."""
        soft = resource.RLIM_INFINITY if nbytes is None else int(nbytes)
        _soft, hard = resource.prlimit(self.pid, resource.RLIMIT_FSIZE)
        resource.prlimit(self.pid, resource.RLIMIT_FSIZE, (soft, hard))

    def output(self) -> str:
        try:
            return self.log.read_text(errors="replace")
        except OSError:
            return ""


@dataclass
class RigOptions:
    # scratch directory: configs, logs, recordings
    workdir: Path
    # the trained policy the supervisor runs (cellctl.faults.harness.ensure_model)
    model: Path
    # sim time / wall time on the driver side (the supervisor runs on wall time)
    rate: float = 5.0
    # world seed (scenes, noise) and the interposer's random choices
    seed: int = 0
    # the cell's id on both networks
    cell_id: str = "faults1"
    # ms the driver-side hub announces as its zenoh lease (a frozen host is seen gone then)
    lease_ms: int = 2000
    # extra sections of the driver side's config ([sim], [arm], …)
    host: dict[str, Any] = field(default_factory=dict)


def host_config(opts: RigOptions) -> dict[str, Any]:
    """The driver side: the sim world with a quicker arm (accelerated cycles: the faults, not
    the arm's travel, are under test) and the bridge's stall watchdog sized for sim time: it
    runs on the sim clock, where a wall hiccup of the loaded host is multiplied by the rate
    (cellctl.run); 250 ms of wall time (a real bridge on its Pi keeps 200 ms)."""
    base = {"cell": {"cell_id": opts.cell_id},
            "sim": {"seed": opts.seed, "arm": {"max_speed": 2000.0, "max_rot_speed": 6.0}},
            "hand": {"node": {"stall_timeout": max(0.25, 0.25 * opts.rate)}}}
    return merge(base, opts.host)


def supervisor_config(opts: RigOptions, data_dir: Path, listen: str) -> dict[str, Any]:
    """The supervisor side: a development bus (no access control: the interposer is the only
    client of the devices' keys), the harness's model, quicker moves, short device deadlines
    (wall seconds, while the devices run at the sim rate: a move's deadline still leaves it
    ten times its travel) so a reply that never comes costs a second, not tens."""
    return {
        "cell": {"cell_id": opts.cell_id, "data_dir": str(data_dir)},
        "bus": {"mode": "peer", "listen": [listen]},
        "arm": {"deadline": 1.0}, "hand": {"deadline": 1.0}, "camera": {"deadline": 1.5},
        "policy": {"model": str(opts.model)},
        "supervisor": {"move_speed": 2000.0, "approach_speed": 400.0, "carry_speed": 2000.0,
                       "ready_timeout": 20.0},
        # the pick area runs to the camera image's +x edge (as a conveyor's end the camera
        # just sees), so a head can lie across the image's edge; heads are placed in the
        # default area (x 400–700) all the same
        "layout": {"pick_area": [400.0, 1200.0, -250.0, 150.0]},
        # files rotate every 20 cycles: a salvage after a failure copies one small file
        "recorder": {"max_cycles": 20},
    }


class Rig:
    """One cell under test. ``async with Rig(opts) as rig:`` brings it up (driver side,
    supervisor, interposer, monitor, operator); every method is what a scenario uses."""

    def __init__(self, opts: RigOptions) -> None:
        self.opts = opts
        self.keys = Keys(opts.cell_id)
        self.work = opts.workdir
        self.work.mkdir(parents=True, exist_ok=True)
        # the harness's sessions reconnect within a tenth of a second when the supervisor
        # they are clients of restarts (zenoh's default backoff waits up to 4 s)
        self._retry = str(self.work / "retry.json5")
        Path(self._retry).write_text(json.dumps({"connect": {"retry": {
            "period_init_ms": 100, "period_max_ms": 200, "period_increase_factor": 1.0}}}))
        self.port_d = free_port()
        self.port_s = free_port()
        self.ep_d = f"tcp/127.0.0.1:{self.port_d}"
        self.ep_s = f"tcp/127.0.0.1:{self.port_s}"
        self.host: Proc | None = None
        self.sup: Proc | None = None
        self.generation = 0
        self.sup_overrides: dict[str, Any] = {}
        self.sup_data: Path = self.work / "sup-0"
        self.run_id = ""
        self.timeline = Timeline()
        self.state = ""
        self._changed = asyncio.Event()
        self._stack = contextlib.ExitStack()
        self.interposer: Interposer | None = None
        self.monitor: Monitor | None = None
        self.ops: Any = None  # the operator's session (supervisor side)
        self.ctl: Any = None  # the fault control's session (driver side)
        self.identity: str | None = None  # the operator's zenoh user (None: no auth)
        self._records: Records | None = None
        self._records_key: tuple[str, str] = ("", "")

    # ------------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> Rig:
        try:
            await self.start_host()
            await self._open_sessions()
            await self.start_supervisor({})
        except BaseException:
            await self.close()
            raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        if self.interposer is not None:
            self.interposer.close()
        if self.monitor is not None:
            self.monitor.close()
        for p in (self.sup, self.host):
            if p is not None:
                await p.stop()
        self._stack.close()

    def _client(self, endpoint: str) -> Any:
        return self._stack.enter_context(open_session(BusConfig(
            mode="client", connect=[endpoint], zenoh_config=self._retry)))

    async def start_host(self) -> None:
        cfg = self.work / "host.toml"
        cfg.write_text(toml_text(host_config(self.opts)))
        self.host = Proc("simhost", "cellctl.faults.simhost",
                         ["--config", str(cfg), "--listen", self.ep_d, "--rate",
                          str(self.opts.rate), "--lease", str(self.opts.lease_ms)],
                         self.work / "logs" / "simhost.log")
        await self.host.start()
        await wait_port(self.port_d, 90, self.host)

    async def _open_sessions(self) -> None:
        self.ctl = self._client(self.ep_d)
        d_mon = self._client(self.ep_d)
        self.monitor = Monitor(d_mon, self.opts.cell_id)
        self.monitor.open()
        await self.wait_driver_side(60)

    async def wait_driver_side(self, timeout: float) -> None:
        """Until the three devices and the fault control hold their tokens on the driver side."""
        end = time.monotonic() + timeout
        want = {self.keys.alive(d) for d in ("arm", "hand", "camera", CONTROL)}
        while True:
            got = await asyncio.to_thread(
                lambda: {str(r.ok.key_expr) for r in self.ctl.liveliness().get(
                    self.keys.alive_all, timeout=1.0) if r.ok is not None})
            if want <= got:
                return
            if time.monotonic() > end:
                raise DeviceTimeout(f"driver side incomplete after {timeout:.0f} s: missing "
                                    f"{sorted(want - got)}; see {self.work / 'logs'}",
                                    device="rig")
            await asyncio.sleep(0.2)

    async def start_supervisor(self, overrides: dict[str, Any], *, same_data: bool = False,
                               child_opts: list[str] | None = None, wait: bool = True,
                               model: Path | None = None) -> Proc:
        """(Re)start the supervisor with the base config + ``overrides``."""
        if self.sup is not None and self.sup.returncode is None:
            await self.sup.stop()
        self.generation += 1
        if not same_data:
            self.sup_data = self.work / f"sup-{self.generation}"
        # a supervisor started otherwise than a scenario's overrides say (another model, a
        # wrapped clock) is replaced before the next scenario
        self.sup_overrides = overrides if model is None and child_opts is None else {
            "__special__": True}
        base = supervisor_config(self.opts, self.sup_data, self.ep_s)
        if model is not None:
            base["policy"]["model"] = str(model)
        cfg_path = self.work / f"supervisor-{self.generation}.toml"
        cfg_path.write_text(toml_text(merge(base, overrides)))
        self.sup_config = cfg_path
        self.sup = Proc(f"supervisor-{self.generation}", "cellctl.cli",
                        ["run", "--config", str(cfg_path)],
                        self.work / "logs" / f"supervisor-{self.generation}.log",
                        CLOCK_JUMP if child_opts is None else child_opts)
        await self.sup.start()
        if wait:
            await self.wait_supervisor()
        return self.sup

    async def wait_supervisor(self, timeout: float = 90.0) -> dict[str, Any]:
        """Until the supervisor listens, the harness's sessions are on it and it sees the three
        devices; returns its status."""
        assert self.sup is not None
        await wait_port(self.port_s, timeout, self.sup)
        if self.interposer is None:
            s_ip = self._client(self.ep_s)
            self.ops = self._client(self.ep_s)
            d_ip = self._client(self.ep_d)
            self.interposer = Interposer(d_ip, s_ip, self.opts.cell_id, seed=self.opts.seed)
            self.interposer.open()
            self._stack.enter_context(undeclaring(self.ops.declare_subscriber(
                self.keys.ctl_events, self._on_event)))
        end = time.monotonic() + timeout
        while True:
            if self.sup.returncode is not None:
                raise DeviceError(f"the supervisor exited with code {self.sup.returncode}; "
                                  f"see {self.sup.log}", device="supervisor")
            try:
                st = (await self.command("status", timeout=2.0)).status or {}
                if all(st.get("devices", {}).values()) and st.get("devices"):
                    self.run_id = run_of(st.get("recording", ""))
                    self.state = str(st.get("state", ""))
                    return st
            except CellError:
                pass
            if time.monotonic() > end:
                raise DeviceTimeout(f"the supervisor did not see its devices within "
                                    f"{timeout:.0f} s; see {self.sup.log}", device="rig")
            await asyncio.sleep(0.2)

    async def prepare(self, overrides: dict[str, Any]) -> None:
        """The cell as a scenario expects it: the supervisor under ``overrides``, every
        device up and seen, the cell idle."""
        if overrides != self.sup_overrides or self.sup is None \
                or self.sup.returncode is not None:
            await self.start_supervisor(overrides)
        await self.wait_driver_side(60)
        await self.wait_supervisor(60)
        if (await self.status()).get("state") in ("fault", "aborted"):
            await self.command("reset")
        await self.wait_resting(60)

    # ------------------------------------------------------------------ the operator
    def _on_event(self, sample: Any) -> None:  # zenoh thread: hand off only
        data = sample.payload.to_bytes()
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(self._event, data, time.monotonic())

    @property
    def _loop(self) -> asyncio.AbstractEventLoop:
        assert self.monitor is not None and self.monitor.loop is not None
        return self.monitor.loop

    def _event(self, data: bytes, t: float) -> None:
        try:
            ev = json.loads(data)
        except ValueError:
            return
        if not isinstance(ev, dict):
            return
        self.timeline.add(t, self.generation, ev)
        if ev.get("kind") == "transition":
            self.state = str(ev.get("target", ""))
        self._changed.set()
        self._changed = asyncio.Event()

    async def command(self, verb: str, cycles: int | None = None, timeout: float = 5.0
                      ) -> CommandReply:
        """An operator's command over the supervisor side (blocking call in a thread)."""
        return await asyncio.to_thread(query_command, self.ops, self.opts.cell_id, verb,
                                       cycles=cycles, sender="fault-harness", timeout=timeout,
                                       identity=self.identity)

    async def status(self) -> dict[str, Any]:
        return (await self.command("status")).status or {}

    async def wait_for(self, pred: Callable[[], bool], timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while not pred():
            left = end - time.monotonic()
            if left <= 0:
                raise DeviceTimeout(f"timed out after {timeout:.0f} s waiting for {what} "
                                    f"(state {self.state})", device="rig")
            with contextlib.suppress(TimeoutError):
                await aio.wait_for(self._changed.wait(), min(left, 0.25))

    async def wait_state(self, *states: str, since: float | None = None,
                         timeout: float = 30.0) -> float:
        """Wait until the supervisor announces entering one of ``states`` (after ``since``);
        returns when it was seen."""
        t0 = time.monotonic() if since is None else since
        found: list[float] = []

        def seen() -> bool:
            for t, g, ev in reversed(self.timeline.events):
                if t < t0:
                    break
                if g == self.generation and ev.get("kind") == "transition" \
                        and ev.get("target") in states:
                    found.append(t)
                    return True
            return False

        await self.wait_for(seen, timeout, f"state {'/'.join(states)}")
        return found[0]

    async def wait_resting(self, timeout: float = 60.0) -> str:
        """Until the supervisor says (status) it rests in idle, fault or aborted."""
        end = time.monotonic() + timeout
        while True:
            st = await self.status()
            if st.get("state") in RESTING:
                self.state = str(st["state"])
                return self.state
            if time.monotonic() > end:
                raise DeviceTimeout(f"the cell did not come to rest within {timeout:.0f} s "
                                    f"(state {st.get('state')})", device="rig")
            with contextlib.suppress(TimeoutError):
                await aio.wait_for(self._changed.wait(), 0.5)

    # ------------------------------------------------------------------ the driver side
    async def order(self, op: str, **args: Any) -> dict[str, Any]:
        """A fault order to the driver-side host; returns the world's truth after it."""
        def ask() -> dict[str, Any]:
            replies = list(self.ctl.get(self.keys.cmd(CONTROL, "order"),
                                        payload=FaultOrder(op, args).encode(), timeout=10.0))
            for r in replies:
                if r.ok is not None:
                    return FaultReply.decode(r.ok.payload.to_bytes()).info
                if r.err is not None:
                    raise DeviceError(f"fault order {op} refused: "
                                      f"{r.err.payload.to_bytes()[:300]!r}", device="simhost")
            raise DeviceTimeout(f"the driver-side host did not answer {op}", device="simhost")
        return await asyncio.to_thread(ask)

    async def truth(self) -> dict[str, Any]:
        return await self.order("truth")

    def recordings(self) -> Path:
        return self.sup_data / self.opts.cell_id / "recordings"

    def cycle_records(self) -> dict[int, dict[str, Any]]:
        """The current run's cycle records (mcap's readers; closed files read once)."""
        key = (str(self.recordings()), self.run_id)
        if self._records is None or self._records_key != key:
            self._records, self._records_key = Records(self.recordings(), self.run_id), key
        return self._records.get()


@contextlib.contextmanager
def undeclaring(decl: Any) -> Any:
    """A zenoh declaration as a context: undeclared on the way out."""
    try:
        yield decl
    finally:
        with contextlib.suppress(Exception):
            decl.undeclare()


@contextlib.asynccontextmanager
async def rig(opts: RigOptions) -> AsyncIterator[Rig]:
    async with Rig(opts) as r:
        yield r


__all__ = ["Proc", "Rig", "RigOptions", "host_config", "merge", "supervisor_config",
           "toml_text", "undeclaring"]
