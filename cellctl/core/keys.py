"""Zenoh key expressions. Every key carries the cell id: a plant runs many cells on one network.

Layout: ``cell/<cell_id>/<device>/<topic>``; device commands are queryables under
``cell/<cell_id>/<device>/cmd/<verb>``; presence is a liveliness token at
``cell/<cell_id>/<device>/alive``; operator commands under
``cell/<cell_id>/ctl/<verb>/<identity>``, where the last chunk is the sender's zenoh user
name: the bus's access control lets a user reach only the keys that end in its own name, so
the key tells the supervisor who sent a command (``cell/<id>/ctl/<verb>`` without it is for
buses that authenticate nobody; the sender is then only a claim).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from cellctl.core.errors import ConfigError

DEVICES = ("arm", "hand", "camera")
CTL_VERBS = ("start", "stop", "abort", "status", "reset")
_CELL_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")


def check_cell_id(cell_id: str) -> str:
    if not _CELL_ID.match(cell_id):
        raise ConfigError(
            f"cell_id {cell_id!r} is not a valid key chunk: use letters, digits, '-' or '_' "
            "(no '/', '*', '$' or spaces), at most 64 characters",
            field="cell_id",
        )
    return cell_id


@dataclass(frozen=True)
class Keys:
    cell_id: str

    def __post_init__(self) -> None:
        check_cell_id(self.cell_id)

    @property
    def root(self) -> str:
        return f"cell/{self.cell_id}"

    def topic(self, device: str, topic: str) -> str:
        return f"{self.root}/{device}/{topic}"

    def cmd(self, device: str, verb: str) -> str:
        return f"{self.root}/{device}/cmd/{verb}"

    def alive(self, device: str) -> str:
        return f"{self.root}/{device}/alive"

    @property
    def alive_all(self) -> str:
        return f"{self.root}/*/alive"

    def supervisor_alive(self, zid: str) -> str:
        """A supervisor's presence token (one chunk deeper than a device's: device presence
        never matches it)."""
        return f"{self.root}/supervisor/{zid}/alive"

    @property
    def supervisors(self) -> str:
        return f"{self.root}/supervisor/*/alive"

    def ctl(self, verb: str) -> str:
        return f"{self.root}/ctl/{verb}"

    def ctl_as(self, verb: str, identity: str) -> str:
        """The command key of ``verb`` sent as zenoh user ``identity``."""
        return f"{self.root}/ctl/{verb}/{identity}"

    def ctl_any(self, verb: str) -> str:
        """What the supervisor declares to hear ``verb`` from any identity."""
        return f"{self.root}/ctl/{verb}/*"

    @property
    def ctl_events(self) -> str:
        return f"{self.root}/ctl/events"

    def teleop(self, topic: str) -> str:
        return f"{self.root}/teleop/{topic}"

    def device_of(self, key: str) -> str | None:
        """The device chunk of a key under this cell, or None if the key is not ours."""
        prefix = self.root + "/"
        if not key.startswith(prefix):
            return None
        rest = key[len(prefix):]
        return rest.split("/", 1)[0] or None
