"""The identity × action table of docs/service.md, "Who may do what": every row an abuse probe
(``cellctl.security.abuse``) or the matching rightful action, tried against a live cell.

The bus-security tests run every row against a production cell brought up from the shipped
files (``tests/cellctl/test_security.py``); the fault-injection harness runs them, grouped, as
scenarios (``cellctl faults run abuse-…``). Each probe gets the cell's credentials
(:class:`Clients`: an outside client's bus as one identity), the cell's endpoint and a trusted
*witness* session that sees what an abuse would change.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from cellctl.core.bus import BusConfig, free_port
from cellctl.core.keys import Keys
from cellctl.security import abuse
from cellctl.security.acl import CellIdentities


class Clients(Protocol):
    """Where a probe gets an identity's bus: a client of ``endpoint`` as ``user`` (with its
    own password unless another is given, e.g. a wrong one)."""

    def client(self, user: str, endpoint: str, password: str | None = None) -> BusConfig: ...


Probe = Callable[[Clients, str, Any], abuse.Verdict]


@dataclass(frozen=True)
class Row:
    who: str  # the identity's role, as the table names it
    what: str  # the action
    allowed: bool  # what a production bus must answer
    probe: Probe


def rows(cell: str, other: str) -> list[Row]:
    """The table for cell ``cell`` (``other``: a second cell of the site, whose credentials
    must open nothing here)."""
    ident = CellIdentities(cell)
    k = Keys(cell)
    arm, camera, hand = ident.device("arm"), ident.device("camera"), ident.device("hand")
    hmi, plc, _cli = ident.operator_users
    fox, dash = ident.viewer_users

    def status_by(sec: Clients, user: str, ep: str) -> Callable[[], object]:
        """Something happens on ctl/events: ``user`` asks the status."""
        return lambda: abuse.command(sec.client(user, ep), cell, "status")

    table = [

        # devices: their own verbs, streams and presence only
        ("arm-node", "publish its own state (arm/state)", True,
         lambda s, ep, w: abuse.publish(s.client(arm, ep), k.topic("arm", "state"), w)),
        ("reflex-bridge", "publish its own tactile stream", True,
         lambda s, ep, w: abuse.publish(s.client(hand, ep), k.topic("hand", "tactile"), w)),
        ("camera-node", "command the arm (arm/cmd/move)", False,
         lambda s, ep, w: abuse.query(s.client(camera, ep), k.cmd("arm", "move"))),
        ("reflex-bridge", "command the arm (arm/cmd/move)", False,
         lambda s, ep, w: abuse.query(s.client(hand, ep), k.cmd("arm", "move"))),
        ("teleop", "command the arm (arm/cmd/move)", False,
         lambda s, ep, w: abuse.query(s.client(ident.teleop, ep), k.cmd("arm", "move"))),
        ("camera-node", "publish fake tactile (hand/tactile)", False,
         lambda s, ep, w: abuse.publish(s.client(camera, ep), k.topic("hand", "tactile"), w)),
        ("teleop", "publish a fake arm state (arm/state)", False,
         lambda s, ep, w: abuse.publish(s.client(ident.teleop, ep), k.topic("arm", "state"), w)),
        ("camera-node", "answer the arm's verb (serve arm/cmd/move)", False,
         lambda s, ep, w: abuse.serve(s.client(camera, ep), k.cmd("arm", "move"), w)),
        ("teleop", "declare its own presence (teleop/alive)", True,
         lambda s, ep, w: abuse.presence(s.client(ident.teleop, ep), k.alive("teleop"), w)),
        # what `cellctl teleop` needs (issue 12): publish the input, follow the arm for its clutch
        ("teleop", "publish the teacher's input (teleop/input)", True,
         lambda s, ep, w: abuse.publish(s.client(ident.teleop, ep), k.teleop("input"), w)),
        ("teleop", "follow the arm (subscribe arm/state)", True,
         lambda s, ep, w: abuse.subscribe(s.client(ident.teleop, ep), k.topic("arm", "state"))),
        ("camera-node", "declare another's presence (teleop/alive)", False,
         lambda s, ep, w: abuse.presence(s.client(camera, ep), k.alive("teleop"), w)),
        ("camera-node", "send an operator command as itself", False,
         lambda s, ep, w: abuse.command(s.client(camera, ep), cell, "status")),
        # teach: drives the devices
        ("cellctl-teach", "command the arm (arm/cmd/move)", True,
         lambda s, ep, w: abuse.query(s.client(ident.teacher, ep), k.cmd("arm", "move"))),
        ("cellctl-teach", "command every cell's arm (cell/*/arm/cmd/move)", False,
         lambda s, ep, w: abuse.query(s.client(ident.teacher, ep), "cell/*/arm/cmd/move")),
        # operators: only command (as themselves), see outcomes and presence
        ("hmi", "ask status as itself (ctl/status/hmi@…)", True,
         lambda s, ep, w: abuse.command(s.client(hmi, ep), cell, "status")),
        ("hmi", "send a command as plc-gateway (impersonation)", False,
         lambda s, ep, w: abuse.command(s.client(hmi, ep), cell, "status", as_identity=plc)),
        ("hmi", "send a command on a wildcard key (ctl/status/*)", False,
         lambda s, ep, w: abuse.query(s.client(hmi, ep), k.ctl_any("status"))),
        ("hmi", "send a command with no identity (ctl/status)", False,
         lambda s, ep, w: abuse.query(s.client(hmi, ep), k.ctl("status"), payload=None)),
        ("hmi", "command the arm (arm/cmd/move)", False,
         lambda s, ep, w: abuse.query(s.client(hmi, ep), k.cmd("arm", "move"))),
        ("hmi", "read the tactile stream", False,
         lambda s, ep, w: abuse.subscribe(s.client(hmi, ep), k.topic("hand", "tactile"))),
        ("hmi", "watch command outcomes (ctl/events)", True,
         lambda s, ep, w: abuse.subscribe(s.client(hmi, ep), k.ctl_events,
                                          trigger=status_by(s, plc, ep))),
        ("dashboard", "read command outcomes (ctl/events)", True,
         lambda s, ep, w: abuse.subscribe(s.client(dash, ep), k.ctl_events,
                                          trigger=status_by(s, hmi, ep))),
        ("plc-gateway", "publish on ctl/events", False,
         lambda s, ep, w: abuse.publish(s.client(plc, ep), k.ctl_events, w)),
        # viewers: only read
        ("foxglove-bridge", "read the arm state", True,
         lambda s, ep, w: abuse.subscribe(s.client(fox, ep), k.topic("arm", "state"))),
        ("foxglove-bridge", "ask status as itself", True,
         lambda s, ep, w: abuse.command(s.client(fox, ep), cell, "status")),
        ("foxglove-bridge", "start the cell (query ctl/start)", False,
         lambda s, ep, w: abuse.command(s.client(fox, ep), cell, "start",
                                        payload=b'{"cycles": 1}')),
        ("dashboard", "abort the cell by a plain put (ctl/abort)", False,
         lambda s, ep, w: abuse.publish(s.client(dash, ep), k.ctl_as("abort", dash), w)),
        ("dashboard", "capture a frame (camera/cmd/capture)", False,
         lambda s, ep, w: abuse.query(s.client(dash, ep), k.cmd("camera", "capture"))),
        ("dashboard", "declare the arm's presence (arm/alive)", False,
         lambda s, ep, w: abuse.presence(s.client(dash, ep), k.alive("teleop"), w)),
        ("dashboard", "publish on ctl/events", False,
         lambda s, ep, w: abuse.publish(s.client(dash, ep), k.ctl_events, w)),
        ("dashboard", "gossip around the supervisor (own listener) to command the arm", False,
         lambda s, ep, w: abuse.gossip_bypass(s.client(dash, ep), f"tcp/127.0.0.1:{free_port()}",
                                              k.cmd("arm", "move"))),
        # authentication
        ("hmi", "connect with a wrong password", False,
         lambda s, ep, w: abuse.connect(s.client(hmi, ep, password="wrong-password-0123"))),
        ("unknown user", "connect", False,
         lambda s, ep, w: abuse.connect(s.client("intruder@x", ep, password="some-password-0123"))),
        ("hmi of another cell", "connect with that cell's credentials", False,
         lambda s, ep, w: abuse.connect(s.client(CellIdentities(other).operator_users[0],
                                                 ep))),
    ]
    return [Row(w, a, ok, p) for w, a, ok, p in table]


def table_markdown(table: list[Row]) -> str:
    """The table as docs/service.md shows it."""
    head = "| identity | action | result |\n| --- | --- | --- |\n"
    return head + "".join(f"| {r.who} | {r.what} | {'allowed' if r.allowed else 'refused'} |\n"
                          for r in table)


__all__ = ["Clients", "Probe", "Row", "rows", "table_markdown"]
