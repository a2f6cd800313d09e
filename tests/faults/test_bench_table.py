"""bench/bench_faults.py's table: every soak cycle starts from the scheduled head, checked.

The driver side here is the fault harness's own SimHost (its world, its fault orders, its truth
reply), driven in process without its sessions: what the bench's ``rig.order`` reaches in the
real rig. The bench once compared a learned soak with a baseline soak that inherited the
learned soak's last head (a head neither lifts stays on the table): these tests fail if the
schedule is not the driver side's draw, or if a cycle that starts dirty goes unnoticed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench.bench_faults import Table
from cellctl.core import config as cfgmod
from cellctl.faults.rig import RigOptions, host_config
from cellctl.faults.seams import FaultOrder, FaultReply
from cellctl.faults.simhost import SimHost


@dataclass
class _Interposer:
    rules: list[Any] = field(default_factory=list)


class _Rig:
    """What Table uses of the rig: its options, the fault orders, the interposer."""

    def __init__(self, tmp: Path, host_sim: dict[str, Any] | None = None) -> None:
        self.opts = RigOptions(workdir=tmp, model=tmp)
        # host_sim: the driver side run with other [sim] options than the bench copied
        host_opts = RigOptions(workdir=tmp, model=tmp, host={"sim": host_sim or {}})
        self.host = SimHost(cfgmod.from_dict(host_config(host_opts), source="<test>"),
                            listen="tcp/127.0.0.1:1")
        self.interposer = _Interposer()

    async def order(self, op: str, **args: Any) -> dict[str, Any]:
        return FaultReply.decode((await self.host.order(FaultOrder(op, args).encode())
                                  ).encode()).info


async def test_each_cycle_gets_the_scheduled_head_and_starts_clean(tmp_path: Path) -> None:
    rig = _Rig(tmp_path)
    table = Table(rig, 4)
    seen = []
    for i in range(4):
        await table.place(i)
        t = rig.host.world.truth_at(None)
        seen.append(t.lettuce_index)
        assert t.state == "on_table"
        assert np.allclose(t.centre[:2], table.heads[i].centre[:2])
        assert t.theta == pytest.approx(table.heads[i].theta)
        assert t.lettuce_index == table.heads[i].lettuce_index
    assert table.problems == []
    # the schedule is the driver side's own draw: its first head is the one the host placed
    # at start (both the same world from the same seed)
    assert table.heads[0].lettuce_index == SimHost(
        cfgmod.from_dict(host_config(rig.opts), source="<test>"),
        listen="tcp/127.0.0.1:1").world.truth_at(None).lettuce_index
    assert len(set(seen)) > 1  # heads, not one head again


@pytest.mark.parametrize(("dirt", "expected"), [
    ("device fault", "faults still active ['saturated_sensor']"),
    ("interposer rule", "interposer rules left"),
    ("other heads", "is not the scheduled"),
])
async def test_a_cycle_that_starts_dirty_is_recorded(tmp_path: Path, dirt: str,
                                                     expected: str) -> None:
    rig = _Rig(tmp_path, {"batch_seed": 9} if dirt == "other heads" else None)
    table = Table(rig, 2)
    table.soak = "baseline soak"
    await table.place(0)
    assert (table.problems == []) == (dirt != "other heads"), table.problems
    if dirt == "device fault":
        await rig.order("set", saturated_sensor=[1, 4])
    elif dirt == "interposer rule":
        rig.interposer.rules.append(type("R", (), {"label": lambda self: "drop pub x"})())
    await table.place(1)
    assert table.problems, dirt
    assert table.problems[-1].startswith("baseline soak: cycle 2: ")
    assert expected in table.problems[-1], table.problems
