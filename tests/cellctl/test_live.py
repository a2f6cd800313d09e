"""Live view: a Foxglove WebSocket client (tests/cellctl/foxglove_ws.py, written from the
protocol spec) connects to a running cell, sees every recorded channel advertised with its
schema, subscribes and receives each channel's messages during cycles — decoded as Foxglove
would, and the same messages the MCAP recording holds."""

from __future__ import annotations

import asyncio
import json
import socket
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from cellctl.core import aio
from cellctl.core.bus import free_port
from cellctl.core.clock import FakeClock
from cellctl.core.config import Config, from_dict
from cellctl.core.errors import ConfigError
from cellctl.live import STOP_TIMEOUT, LiveSettings, attach, load_live_settings
from cellctl.recorder import SCHEMAS, TOPICS, Recorder
from cellctl.settings import RecorderSettings
from cellctl.supervisor import Supervisor
from tests.cellctl.foxglove_ws import Viewer, spawn_viewer
from tests.cellctl.supervisor_fakes import Rig

PROTOBUF = {t for t, s in TOPICS.items() if s.startswith("foxglove.")}


def live_config(port: int, **extra: Any) -> Config:
    return from_dict({"live": {"port": port, **extra}})


async def wait_topics(viewer: Viewer, topics: set[str], timeout: float = 20.0) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not topics <= set(viewer.received):
        assert loop.time() < end, f"never received: {topics - set(viewer.received)}"
        await asyncio.sleep(0.05)


def mcap_counts(path: Path) -> dict[str, int]:
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    assert s is not None and s.statistics is not None
    return {s.channels[c].topic: n for c, n in s.statistics.channel_message_counts.items()}


async def run_rig(rec: Recorder, cycles: int, cell: str = "live1") -> dict[str, Any]:
    rig = Rig(cell)
    async with Supervisor(rig.config, None, rig.policy, clock=FakeClock(), recorder=rec,
                          **rig.kwargs()) as sup:
        rig.presence.all()
        await asyncio.sleep(0.01)
        await sup.start(cycles=cycles)
        assert await sup.wait_resting(20) == "idle"
        rec.command("status", "hmi@live1", "query", True, "", "idle", "idle",
                    authenticated=True)
        return sup.status()


@pytest.mark.timeout(60)
async def test_viewer_sees_every_channel_and_receives_what_is_recorded(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, RecorderSettings(), cell_id="live1", run_id="t")
    view = attach(rec, live_config(free_port()))
    assert view is not None and view.url().startswith("ws://127.0.0.1:")
    viewer = await Viewer(view.url()).connect()
    try:
        await viewer.wait_channels(set(TOPICS))
        by_topic = {c.topic: c for c in viewer.channels.values()}
        for topic, schema in TOPICS.items():
            ch = by_topic[topic]
            assert ch.schema_name == schema
            if topic in PROTOBUF:
                assert (ch.encoding, ch.schema_encoding) == ("protobuf", "protobuf")
            else:
                assert (ch.encoding, ch.schema_encoding) == ("json", "jsonschema")
                assert set(SCHEMAS[topic]["properties"]) <= set(
                    json.loads(ch.schema)["properties"])
        await viewer.subscribe_all()
        await asyncio.sleep(0.3)  # the server applies the subscriptions
        status = await run_rig(rec, 2)
        assert status["cycle_count"] == 2 and status["successes"] == 2
        await wait_topics(viewer, set(TOPICS))
        rec.close()  # the recording is complete, and the live server stops with it
        await asyncio.sleep(0.2)
        assert not viewer.errors, viewer.errors[:3]
        recorded = mcap_counts(rec.files[0])
        live = {t: len(v) for t, v in viewer.received.items()}
        assert live == recorded  # subscribed before the first cycle: every message, live
        for topic in SCHEMAS:  # every field a viewer sees is described by its schema
            props = set(json.loads(by_topic[topic].schema)["properties"])
            for _, msg in viewer.received[topic]:
                assert set(msg) <= props, (topic, set(msg) - props)
        depth = viewer.received["/camera/depth"][0][1]
        assert (depth.width, depth.height, depth.encoding) == (512, 424, "16UC1")
        assert len(depth.data) == depth.step * depth.height
        cycle = viewer.received["/cell/cycle"][-1][1]
        assert cycle["outcome"] == "success" and cycle["cycle"] == 2
        assert viewer.received["/ctl/command"][0][1]["sender"] == "hmi@live1"
        tf = viewer.received["/tf"][0][1]
        assert {t.child_frame_id for t in tf.transforms} == {"camera", "tcp"}
    finally:
        await viewer.close()
        rec.close()


@pytest.mark.timeout(60)
async def test_recording_off_still_serves_live(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, RecorderSettings(enabled=False), cell_id="live1", run_id="t")
    view = attach(rec, live_config(free_port()))
    assert view is not None
    viewer = await Viewer(view.url()).connect()
    try:
        await viewer.wait_channels(set(TOPICS))
        await viewer.subscribe_all()
        await asyncio.sleep(0.3)
        await run_rig(rec, 1)
        await wait_topics(viewer, {"/cell/cycle", "/hand/tactile", "/camera/depth"})
        assert not list(tmp_path.iterdir()), "recording off writes no file"
    finally:
        await viewer.close()
        rec.close()


@pytest.mark.timeout(60)
async def test_a_stalled_viewer_costs_the_cell_nothing(tmp_path: Path) -> None:
    """A viewer (its own process) that subscribes to everything, then never reads its socket
    again (a frozen laptop): the cycles finish, and shutting down does not wait for it (the
    SDK's server stop alone waits for ever)."""
    rec = Recorder(tmp_path, RecorderSettings(), cell_id="live1", run_id="t")
    view = attach(rec, live_config(free_port(), backlog=16))
    assert view is not None
    proc = await asyncio.to_thread(spawn_viewer, view.url(), "stall")
    try:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        # the supervisor closes the recorder, and so the server, on the way out: without the
        # stop's timeout this never returns
        status = await run_rig(rec, 3)
        assert status["successes"] == 3
        assert view.server is None and loop.time() - t0 < 20 + STOP_TIMEOUT
    finally:
        proc.kill()
        proc.wait()


def test_port_in_use_leaves_the_cell_running_without_live_view(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        rec = Recorder(tmp_path, RecorderSettings(enabled=False), cell_id="live1")
        assert attach(rec, live_config(port)) is None
        assert not rec.active  # nothing takes messages: the calls stay free


def test_off_by_default() -> None:
    rec = Recorder("/nonexistent", RecorderSettings(enabled=False), cell_id="live1")
    assert attach(rec, Config()) is None
    assert load_live_settings({}).port == 0


@pytest.mark.parametrize("fields, field", [
    ({"port": 70000}, "live.port"),
    ({"port": "8765"}, "live.port"),
    ({"port": 8765, "host": "0.0.0.0"}, "live.host"),
    ({"port": 8765, "host": "192.0.2.7", "allow_remote": True}, "live.tls_certificate"),
    ({"port": 8765, "tls_certificate": "/etc/cert.pem"}, "live.tls_certificate"),
    ({"port": 8765, "backlog": 1}, "live.backlog"),
    ({"port": 8765, "bogus": 1}, "live.bogus"),
])
def test_bad_live_settings_name_the_field(fields: dict[str, Any], field: str) -> None:
    with pytest.raises(ConfigError) as ei:
        load_live_settings({"live": fields})
    assert ei.value.context["field"] == field


def test_remote_needs_both_flags_and_tls() -> None:
    s = LiveSettings(port=8765, host="192.0.2.7", allow_remote=True,
                     tls_certificate="/c.pem", tls_private_key="/k.pem")
    assert s.enabled


@pytest.mark.timeout(180)
async def test_a_viewer_connected_to_cellctl_run_receives_every_channel(
        trained_model: Path, tmp_path: Path) -> None:
    """The embedded `cellctl run` with ``--live``: a viewer connects while it runs and gets
    every recorded channel, the operator command channel included (a `status` sent over
    zenoh while the cycles run)."""
    from cellctl.commands import query_command
    from cellctl.core.bus import BusConfig, open_session
    from cellctl.run import EmbeddedOptions, run_embedded

    port = free_port()
    lines: list[str] = []
    opts = EmbeddedOptions(cycles=2, model=trained_model, data_dir=tmp_path,
                           overrides={"live": {"port": port}})
    run = asyncio.create_task(run_embedded(opts, echo=lines.append))
    viewer = await Viewer(f"ws://127.0.0.1:{port}").connect(timeout=60)
    try:
        await viewer.wait_channels(set(TOPICS))
        await viewer.subscribe_all()
        loop = asyncio.get_running_loop()
        while not any(ln.startswith("cell sim1 on ") for ln in lines):
            await asyncio.sleep(0.05)
        endpoint = next(ln for ln in lines if ln.startswith("cell sim1 on ")).split()[3]
        with open_session(BusConfig(mode="client", connect=[endpoint])) as session:
            reply = await loop.run_in_executor(None, lambda: query_command(
                session, "sim1", "status", sender="test@viewer", timeout=10.0))
        assert reply.ok
        result = await aio.wait_for(run, 150)
        assert result["status"]["cycle_count"] == 2
        await wait_topics(viewer, set(TOPICS))
        assert not viewer.errors, viewer.errors[:3]
        assert any(ln.startswith(f"live view: ws://127.0.0.1:{port}") for ln in lines)
        outcomes = [m["outcome"] for _, m in viewer.received["/cell/cycle"]]
        assert len(outcomes) == 2
    finally:
        await viewer.close()
        if not run.done():
            run.cancel()
