"""The bounded soak (CI): cycles on the simulated cell behind the interposer, a fault drawn
into about one in twenty, every cycle judged by the independent monitor. The long soak
(≥ 1,000 cycles) is ``bench/bench_faults.py``; ``-m slow`` runs the 200-cycle one here."""

from __future__ import annotations

from pathlib import Path

import pytest

from cellctl.faults.rig import Rig, RigOptions
from cellctl.faults.soak import soak


async def _soak(model: Path, work: Path, cycles: int, share: float) -> None:
    async with Rig(RigOptions(workdir=work, model=model)) as rig:
        await rig.prepare({})
        rep = await soak(rig, cycles, share=share, seed=7)
    text = "\n".join(rep.lines())
    print(text)
    assert rep.cycles >= cycles, text
    assert not rep.errors, "\n".join(rep.errors)
    assert not rep.lost, f"cycles without a record: {rep.lost}"
    assert rep.injected >= 1 and rep.survived == rep.injected, text
    assert not rep.unsafe, "\n".join(rep.unsafe)


@pytest.mark.timeout(600)
async def test_bounded_soak(faults_model: Path, tmp_path: Path) -> None:
    # 20 cycles with a raised share (20 %): at 5 % so few cycles would often draw no fault
    await _soak(faults_model, tmp_path, 20, 0.2)


@pytest.mark.slow
@pytest.mark.timeout(1800)
async def test_soak_200_cycles(faults_model: Path, tmp_path: Path) -> None:
    await _soak(faults_model, tmp_path, 200, 0.05)
