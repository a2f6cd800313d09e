"""The Camera contract, one suite for every backend: sim (shared world) and freenect2 (fake
pylibfreenect2 device)."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.messages import DepthFrame
from tests.drivers.contract import backends

BACKENDS = ["sim", "freenect2"]


def check_depth(f: DepthFrame) -> None:
    f.validate()
    assert f.depth.shape == (424, 512) and f.depth.dtype == np.uint16
    valid = f.depth[f.depth > 0]
    assert valid.size > 0.5 * f.depth.size
    # every valid pixel is a plausible Kinect v2 range; anything else must have been zeroed
    assert valid.min() >= 300 and valid.max() <= 8000


@pytest.mark.parametrize("backend", BACKENDS)
async def test_capture_is_fresh_depth_with_invalid_zero(backend: str, monkeypatch,
                                                        tmp_path) -> None:
    async with backends.camera(backend, monkeypatch, tmp_path) as h:
        t0 = h.clock.now()
        a = await h.device.capture()
        b = await h.device.capture(color=False)
        for f in (a, b):
            check_depth(f)
            assert not f.reference
        assert (a.depth == 0).any()  # the sensor has invalid pixels; they read 0
        assert a.stamp >= t0 and b.stamp >= a.stamp and b.seq > a.seq
        assert a.color_jpeg.size > 0 and a.color_width > 0 and a.color_height > 0
        assert b.color_jpeg.size == 0


@pytest.mark.parametrize("backend", BACKENDS)
async def test_reference_frame(backend: str, monkeypatch, tmp_path) -> None:
    async with backends.camera(backend, monkeypatch, tmp_path) as h:
        r = await h.device.reference()
        check_depth(r)
        assert r.reference
