"""A production cell from the shipped files, on loopback, for the security tests.

The supervisor's ``[bus]``, the arm's and camera's ``[<device>.node]`` (systemd/
cell.production.toml), the hand bridge's (systemd/bridge.production.toml) and the access
control (systemd/zenoh-cell.json5, used as shipped) are loaded by cellctl's own config code;
the test only points endpoints at free loopback ports, gives each node its own credentials
directory (what systemd's LoadCredential= gives each unit) with passwords generated here and
certificates made here with trustme, and swaps the device *backends* for the shared sim
world (the backends are not what is under test; the bus is).
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import dataclasses
import os
import tomllib
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import trustme

from cellctl.core import config as cfgmod
from cellctl.core.bus import CREDENTIALS_ENV, BusConfig, free_port
from cellctl.security.acl import SITE_ROUTER, CellIdentities, write_secrets

ROOT = Path(__file__).resolve().parents[2]
SYSTEMD = ROOT / "systemd"
CELL_TOML = SYSTEMD / "cell.production.toml"
BRIDGE_TOML = SYSTEMD / "bridge.production.toml"
CELL_ACL = SYSTEMD / "zenoh-cell.json5"
ROUTER_ACL = SYSTEMD / "zenoh-site-router.json5"


def shipped(path: Path) -> dict[str, Any]:
    return tomllib.loads(path.read_text())


CELL = shipped(CELL_TOML)["cell"]["cell_id"]


@contextlib.contextmanager
def credentials(directory: Path) -> Iterator[None]:
    """This process's $CREDENTIALS_DIRECTORY, as systemd sets it for one unit."""
    old = os.environ.get(CREDENTIALS_ENV)
    os.environ[CREDENTIALS_ENV] = str(directory)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(CREDENTIALS_ENV, None)
        else:
            os.environ[CREDENTIALS_ENV] = old


class Secrets:
    """Passwords for every identity of some cells, certificates of one CA, and a credentials
    directory per node (0700, files 0600)."""

    def __init__(self, root: Path, cells: tuple[str, ...] = (CELL,)) -> None:
        self.root = root
        self.passwords: dict[str, str] = {}
        for c in cells:
            self.passwords.update(write_secrets(c, root / "secrets" / c))
        self.passwords[SITE_ROUTER] = write_secrets(
            "site", root / "secrets" / "site", [SITE_ROUTER])[SITE_ROUTER]
        self.ca = trustme.CA()
        self.tls = root / "tls"
        self.tls.mkdir()
        self.ca.cert_pem.write_to_path(str(self.tls / "ca.pem"))

    def users_file(self, cell: str) -> Path:
        return self.root / "secrets" / cell / "zenoh-users.txt"

    def cert(self, cn: str, ca: trustme.CA | None = None) -> tuple[Path, Path]:
        """(certificate, key) for common name ``cn``, valid for localhost/127.0.0.1."""
        issued = (ca or self.ca).issue_cert("localhost", "127.0.0.1", common_name=cn)
        cert = self.tls / f"{cn}.{id(ca)}.pem"
        key = self.tls / f"{cn}.{id(ca)}.key"
        issued.cert_chain_pems[0].write_to_path(str(cert))
        issued.private_key_pem.write_to_path(str(key))
        key.chmod(0o600)
        return cert, key

    def node_dir(self, name: str, files: dict[str, str | Path]) -> Path:
        """A credentials directory: credential name → text or a file to copy."""
        d = self.root / "credentials" / name
        d.mkdir(parents=True, mode=0o700)
        for cred, src in files.items():
            p = d / cred
            p.write_text(src.read_text() if isinstance(src, Path) else src + "\n")
            p.chmod(0o600)
        return d

    def client(self, user: str, endpoint: str, password: str | None = None,
               **kw: Any) -> BusConfig:
        """An outside client's bus (operator station, viewer, attacker) as ``user``."""
        pw = self.passwords[user] if password is None and user in self.passwords else password
        return BusConfig(mode="client", connect=[endpoint], user=user, password=pw, **kw)


@dataclasses.dataclass
class ProductionFiles:
    """The shipped configs pointed at loopback: the supervisor's and each driver's bus."""

    cell: cfgmod.Config  # the supervisor's (cell.production.toml)
    endpoint: str  # where the cell's nodes connect
    supervisor_bus: BusConfig  # resolved under its credentials
    driver_buses: dict[str, BusConfig]  # resolved under each unit's credentials
    driver_configs: dict[str, cfgmod.Config]


def production_files(secrets: Secrets, *, model: Path | None, data_dir: Path,
                     router: str | None = None, rate: float = 5.0) -> ProductionFiles:
    from drivers.cli import driver_bus

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    data = shipped(CELL_TOML)
    bus = data["bus"]
    bus["listen"] = [ep]
    bus["connect"] = [router] if router else []
    bus["zenoh_config"] = str(CELL_ACL)  # as shipped
    sup_cert, sup_key = secrets.cert(bus["user"])
    bus["tls_root_ca"] = str(secrets.tls / "ca.pem")
    bus["tls_certificate"] = str(sup_cert)
    data["cell"]["data_dir"] = str(data_dir)
    data["policy"]["model"] = str(model) if model else ""
    data.setdefault("sim", {})["seed"] = 11
    # the test's small model (60 demonstrations) would refuse many live states as out of
    # distribution and fault the cycle; the bus, not the refusal, is under test here
    data["supervisor"]["refuse_out_of_distribution"] = False
    for dev in ("arm", "camera"):
        data[dev] = {"backend": "sim", "deadline": data[dev]["deadline"],
                     "node": {**data[dev]["node"], "connect": [ep]}}
    bridge = shipped(BRIDGE_TOML)
    data["hand"] = {"backend": "sim", "deadline": data["hand"]["deadline"],
                    # the bridge's stall watchdog runs on sim time (see cellctl.run)
                    "node": {**bridge["hand"]["node"], "connect": [ep],
                             "stall_timeout": max(0.2, 0.1 * rate)}}
    assert bridge["cell"]["cell_id"] == data["cell"]["cell_id"]
    sup_creds = secrets.node_dir("cellctl", {
        "bus-password": secrets.passwords[bus["user"]],
        "zenoh-users": secrets.users_file(data["cell"]["cell_id"]), "tls-key": sup_key})
    cell = cfgmod.from_dict(copy.deepcopy(data), source=str(CELL_TOML))
    with credentials(sup_creds):
        sup_bus = cell.bus.resolved()
    buses: dict[str, BusConfig] = {}
    configs: dict[str, cfgmod.Config] = {}
    for dev in ("arm", "hand", "camera"):
        user = data[dev]["node"]["user"]
        d = secrets.node_dir(f"driver-{dev}", {"bus-password": secrets.passwords[user]})
        configs[dev] = cfgmod.from_dict(copy.deepcopy(data), source=str(CELL_TOML))
        with credentials(d):  # the unit holds only its own password
            buses[dev] = driver_bus(configs[dev], dev).resolved()
    return ProductionFiles(cell, ep, sup_bus, buses, configs)


@contextlib.asynccontextmanager
async def driver_nodes(files: ProductionFiles, *, rate: float = 5.0
                       ) -> AsyncIterator[Any]:
    """The three `cellctl driver` nodes (drivers.cli.run_driver), each on its own session and
    identity, sharing one sim world; yields the world and its clock. The clock is the sim's
    leashed one, as in `cellctl run` and the fault harness's production rig: on a plain scaled
    clock a loaded host's hiccups, times the rate, reached the supervisor's device deadlines
    (3 of 4 runs beside 3 busy loops: camera call > 3.0 s, no tactile sample for 0.55 s). It is
    the view leash as in `cellctl run`: a supervisor built in this process on it should be held
    to its view of the tactile stream (cellctl.run.hold_to_view; once seen in CI beside two study
    runs without: no tactile sample for 0.52 s mid-close)."""
    from drivers.cli import run_driver
    from drivers.sim.clock import ViewLeash
    from drivers.simcell import build_world

    clock = ViewLeash(rate)  # the world waits for the hand bridge, renders and the supervisor
    world = build_world(files.cell, clock)
    world.new_scene()
    stop = asyncio.Event()
    ups = {dev: asyncio.Event() for dev in files.driver_buses}
    tasks = [asyncio.create_task(run_driver(
        files.driver_configs[dev], dev, "sim", stop, (lambda _n, e=ups[dev]: e.set()),
        bus=bus, clock=clock, world=world, signals=False))
        for dev, bus in files.driver_buses.items()]
    try:
        pending = {asyncio.ensure_future(e.wait()) for e in ups.values()}
        while pending:
            done, pending = await asyncio.wait({*pending, *tasks}, timeout=30,
                                               return_when=asyncio.FIRST_COMPLETED)
            pending -= set(tasks)
            for t in tasks:
                if t.done():
                    t.result()  # why a node could not start
            if not done:
                raise TimeoutError("the driver nodes did not come up within 30 s")
        yield world, clock
    finally:
        stop.set()
        for t in tasks:
            with contextlib.suppress(Exception):
                await t


def identities() -> CellIdentities:
    return CellIdentities(CELL)
