"""The Hand contract, one suite for every backend: sim (shared world) and ros (fake rospy +
fake reflex_takktile driver)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from cellctl.core import aio
from drivers.messages import TactileSample
from tests.drivers.contract import backends

BACKENDS = ["sim", "ros"]


async def read(h: backends.Harness, n: int) -> list[TactileSample]:
    return [await aio.wait_for(h.device.read(), 2) for _ in range(n)]


@pytest.mark.parametrize("backend", BACKENDS)
async def test_samples_are_well_formed_at_the_period(backend: str, monkeypatch) -> None:
    async with backends.hand(backend, monkeypatch) as h:
        samples = await read(h, 16)
        for s in samples:
            assert isinstance(s, TactileSample)
            s.validate()
            assert s.pressure.shape == (3, 9) and s.contact.shape == (3, 9)
            assert s.flex.shape == (3,)
        seqs = [s.seq for s in samples]
        assert all(b > a for a, b in itertools.pairwise(seqs))
        dt = float(np.median(np.diff([s.stamp for s in samples])))
        assert 0.6 * h.period <= dt <= 1.6 * h.period


@pytest.mark.parametrize("backend", BACKENDS)
async def test_velocity_closes_and_stop_holds(backend: str, monkeypatch) -> None:
    async with backends.hand(backend, monkeypatch) as h:
        await h.device.set_position((0.0, 0.0, 0.0), 0.0)
        await read(h, 4)
        start = (await read(h, 1))[0].flex.copy()
        lag = int(np.ceil(h.latency / h.period))  # samples before a command acts
        await h.device.set_velocity((0.8, 0.8, 0.8))
        closing = await read(h, 10 + lag)
        assert np.all(closing[-1].flex > start + 0.1), (start, closing[-1].flex)
        await h.device.stop()
        await read(h, 3 + lag)  # the command reaches the motors
        held = await read(h, 8)
        drift = np.abs(held[-1].flex - held[0].flex)
        assert np.all(drift < 0.03), drift
