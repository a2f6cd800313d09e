"""``cellctl run``: the cell's main job.

With no config it is the **embedded default** a new user meets first: the shared sim world and
the three driver nodes (``drivers.simcell``) plus the supervisor, on loopback zenoh, a policy
taught by the simulated teacher and trained at first use (cached under the data directory, so
later runs start at once), N cycles at accelerated sim time on the unseen test batch, one MCAP
recording, and a printed summary.

With ``--config`` it runs against whatever drivers are on the bus (the systemd service): the
supervisor serves the ``ctl`` verbs and idles until told to start (or runs ``--cycles`` at once
and exits when they are done).

The supervisor, the sim cell and training are imported inside the functions that use them:
``cellctl`` imports this module to register ``run`` for every verb, and ``cellctl status`` must
not wait for scikit-learn (docs/architecture.md).
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cellctl.core import config as cfgmod
from cellctl.core import log as cell_log
from cellctl.core.bus import BusConfig, open_session
from cellctl.core.errors import CellError, PolicyError

DEFAULT_MODEL_NAME = "sim-default"


@dataclass
class EmbeddedOptions:
    # grasp cycles to run on the unseen test batch
    cycles: int = 10
    # sim time runs up to this many times faster than wall time. The hand bridge's 40 Hz loop
    # shares the one event loop with the sim, the nodes and the supervisor, so the sim's clock
    # waits for the bridge whenever the host falls behind (drivers/sim/clock.py): at any rate
    # the fingers never run on past a stop the bridge had no time to send, a busy host only
    # slows the run down (the summary says by how much). 5× keeps up on an idle 2-core machine
    # (bench/bench_embedded.py)
    rate: float = 5.0
    # seed of the world (lettuce batch, poses) and of the teacher
    seed: int = 0
    # trained model to use; None = the cached default, taught and trained at first use
    model: Path | None = None
    # where recordings and the cached default model go (per cell, per run)
    data_dir: Path = Path("runs")
    # demonstrations the simulated teacher gives when the default model is trained
    demos: int = 200
    # how the first-use demonstrations are given: "direct" = the sim teacher's intended grasps on
    # rendered scenes of the teaching batch (seconds); "teleop" = the teacher drives the teleop
    # topic through `cellctl teach` over the bus (the full path; minutes)
    teacher: str = "direct"
    # share of the teacher's demonstrations that go wrong (paper: 28 of 525 ≈ 5 %)
    inconsistent: float = 0.06
    # extra TOML sections (e.g. [supervisor], [sim]) layered over the embedded defaults
    overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.cycles < 1:
            raise cfgmod.ConfigError("--cycles must be >= 1", field="cycles")
        if not self.rate > 0:
            raise cfgmod.ConfigError("--rate must be > 0", field="rate")
        if self.demos < 20:
            raise cfgmod.ConfigError("--demos must be >= 20 (the folds need them)",
                                     field="demos")
        if self.teacher not in ("direct", "teleop"):
            raise cfgmod.ConfigError("--teacher must be direct or teleop", field="teacher")
        if not 0.0 <= self.inconsistent < 0.5:
            raise cfgmod.ConfigError("--inconsistent must be in [0, 0.5)", field="inconsistent")


#: the embedded cell's simulated hand obeys as late as a real one: each command lands 50–100 ms
#: after it is sent (the ReFlex hand node: 40–130 ms, drivers/base.py) and a closing finger
#: slows at 10 rad/s² (swept, not anchored: docs/experiment.md). The bridge plans its stops with
#: that latency and stops a finger predicted past the ceiling on its own while another has yet
#: to touch (drivers/reflex/bridge.py); its threshold stop leads by 0.75 of the lag, so a
#: finger settles on its threshold rather than 9 counts past it (median; hand.node.
#: threshold_lead); [hand] in the overrides replaces these keys
EMBEDDED_HAND: dict[str, Any] = {"command_lag_min": 0.05, "command_lag_max": 0.10,
                                 "deceleration": 10.0, "node": {"threshold_lead": 0.75}}


def hold_to_view(sup: Any, clock: Any) -> None:
    """Hold the sim ``clock`` (drivers.sim.clock.ViewLeash) to every tactile sample the
    supervisor's tactile task takes (see ViewLeash: zenoh's delivery can lag a loaded host)."""
    took = sup.tactile.record

    def record(sample: Any, spt: Any) -> None:
        clock.seen(float(sample.stamp))
        if took is not None:
            took(sample, spt)

    sup.tactile.record = record


def embedded_config(opts: EmbeddedOptions) -> cfgmod.Config:
    data: dict[str, Any] = {"cell": {"cell_id": "sim1", "data_dir": str(opts.data_dir)},
                            "hand": copy.deepcopy(EMBEDDED_HAND)}
    for k, v in opts.overrides.items():
        data[k] = {**data[k], **v} if isinstance(v, dict) and isinstance(data.get(k), dict) \
            else v
    return cfgmod.from_dict(data, source="<embedded default>")


def default_model_dir(opts: EmbeddedOptions, cell_id: str) -> Path:
    return (opts.data_dir / cell_id / "models" / f"{DEFAULT_MODEL_NAME}-{opts.teacher}-"
            f"seed{opts.seed}-n{opts.demos}-i{opts.inconsistent:g}")


async def ensure_policy(opts: EmbeddedOptions, cfg: cfgmod.Config, session: Any, cell: Any,
                        echo: Any) -> Any:
    """The policy for the embedded run: ``--model``, else the cached default, else teach the
    simulated teacher's demonstrations on the teaching batch and train (Algorithm 1)."""
    from policies.policy import Policy

    if opts.model is not None:
        return Policy.load(opts.model)
    target = default_model_dir(opts, cfg.cell.cell_id)
    if target.exists():
        try:
            return Policy.load(target)
        except PolicyError as err:
            echo(f"cached default model unusable ({err.message}); teaching and training anew")
    from policies.dataset import load_demos
    from policies.train import TrainOptions, train

    demo_dir = opts.data_dir / cfg.cell.cell_id / "demos"
    demo_dir.mkdir(parents=True, exist_ok=True)
    csv = demo_dir / f"{target.name}.csv"
    if csv.exists():
        csv.unlink()  # a half set from an interrupted first run: teach it again whole
    echo(f"first run: the simulated teacher gives {opts.demos} demonstrations "
         f"({opts.inconsistent:.0%} inconsistent, {opts.teacher}) on the teaching batch …")
    t0 = time.monotonic()
    if opts.teacher == "teleop":
        from cellctl.core.keys import Keys
        from cellctl.sim_teacher import teach_sim

        cell.world.use_batch("teach")
        rep = await teach_sim(session, Keys(cfg.cell.cell_id), csv, n=opts.demos,
                              inconsistent=opts.inconsistent, seed=opts.seed, config=cfg,
                              world=cell.world)
        echo(f"  {rep.n_written} demonstrations written ({rep.n_success} verified successes) "
             f"in {time.monotonic() - t0:.0f} s → {csv}")
    else:
        from cellctl.teach.direct import write_direct_demos

        n = await asyncio.to_thread(write_direct_demos, csv, opts.demos, opts.seed,
                                    opts.inconsistent)
        echo(f"  {n} demonstrations in {time.monotonic() - t0:.0f} s → {csv}")
    echo("training the policy (consistency filter, eq. 3; ε-SVR, eq. 4–5) …")
    t0 = time.monotonic()
    demos = load_demos(csv)
    report = await asyncio.to_thread(train, demos, target, TrainOptions(seed=opts.seed))
    echo(f"  kept {report.get('n_kept')} of {report.get('n_demos')} demonstrations, trained in "
         f"{time.monotonic() - t0:.0f} s → {target}")
    return Policy.load(target)


async def run_embedded(opts: EmbeddedOptions, echo: Any = print,
                       on_cycle: Any = None) -> dict[str, Any]:
    from cellctl.commands import CommandServer
    from cellctl.mcap_io import summarize
    from cellctl.supervisor import build
    from drivers.sim.clock import ViewLeash
    from drivers.simcell import sim_cell

    cfg = embedded_config(opts)
    clock = ViewLeash(opts.rate)
    async with sim_cell(cfg, rate=opts.rate, seed=opts.seed, clock=clock) as cell:
        with open_session(BusConfig(connect=list(cell.bus.listen))) as session:
            policy = await ensure_policy(opts, cfg, session, cell, echo)
            cell.world.use_batch("test")
            cell.world.new_scene()
            sup = build(cfg, session, policy, clock=cell.clock)
            hold_to_view(sup, clock)
            async with sup:
                server = CommandServer(session, sup)
                echo(f"cell {cfg.cell.cell_id} on {cell.bus.listen[0]} (try: cellctl status "
                     f"--cell {cfg.cell.cell_id} --connect {cell.bus.listen[0]}); running "
                     f"{opts.cycles} cycles at {opts.rate:g}× sim time …")
                from cellctl.live import echo_urls

                echo_urls(sup.recorder, echo)
                if on_cycle is not None:  # a progress bar: each finished cycle's summary
                    sup.event_hooks.append(
                        lambda e: on_cycle(e) if e.get("kind") == "cycle" else None)
                await sup.wait_devices(timeout=15.0)
                t0 = time.monotonic()
                sim0, slip0 = cell.clock.now(), _slipped(cell.clock)
                try:
                    status = await sup.run_cycles(opts.cycles)
                finally:
                    server.close()
                wall = time.monotonic() - t0
                sim = cell.clock.now() - sim0
                waited = _slipped(cell.clock) - slip0
            files = list(sup.recorder.files) if sup.recorder is not None else []
    summaries = [summarize(f) for f in files if Path(f).exists()]
    return {"status": status, "wall_s": wall, "recordings": [str(f) for f in files],
            "summaries": summaries, "model_checksum": str(getattr(policy, "checksum", "")),
            "rate": opts.rate, "sim_s": sim, "sim_rate": sim / wall if wall > 0 else 0.0,
            "waited_for_bridge_s": waited}


def _slipped(clock: Any) -> float:
    """Sim s the world has waited for the hand bridge (0 for a clock without a leash)."""
    return float(getattr(clock, "slipped", 0.0))


def summary_lines(result: dict[str, Any]) -> list[str]:
    s = result["status"]
    n = s.get("cycle_count", 0)
    ok = s.get("successes", 0)
    lines = [f"cycles {n}, successes {ok} ({ok / n:.0%})" if n else "no cycle completed",
             f"state {s.get('state')}, wall time {result['wall_s']:.1f} s, model "
             f"{result['model_checksum'][:12]}"]
    outcomes: dict[str, int] = {}
    phases: dict[str, list[float]] = {}
    for summ in result["summaries"]:
        for k, v in summ.get("outcomes", {}).items():
            outcomes[k] = outcomes.get(k, 0) + v
        for k, v in summ.get("phases", {}).items():
            phases.setdefault(k, []).extend([v["mean_s"]] * v["n"])
    if outcomes:
        lines.append("outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())))
    if phases:
        lines.append("mean phase durations (sim s): " + ", ".join(
            f"{k} {sum(v) / len(v):.2f}" for k, v in phases.items()))
    if s.get("last_fault"):
        lf = s["last_fault"]
        lines.append(f"last fault: {lf.get('error')} in {lf.get('state')}: {lf.get('message')}")
    waited = float(result.get("waited_for_bridge_s", 0.0))
    rate, achieved = float(result.get("rate", 0.0)), float(result.get("sim_rate", 0.0))
    if waited > 0.0 and achieved < 0.95 * rate:
        lines.append(
            f"sim time ran at {achieved:.1f}× (asked {rate:g}×): this host was too busy for the "
            f"hand bridge's 40 Hz at {rate:g}×, so the sim waited {waited:.1f} s (sim) for it "
            "rather than let the fingers close past a stop the bridge had not yet sent")
    over = [c for summ in result["summaries"] for c in summ.get("pressure", {}).get(
        "over_ceiling", [])]
    if over:
        lines.append(f"PRESSURE CEILING PASSED in {len(over)} close(s): " + "; ".join(
            f"cycle {c['cycle']} finger {c['finger'] + 1} read {c['value']:.0f}" for c in over))
    for r in result["recordings"]:
        lines.append(f"recording: {r}  (open in Foxglove with docs/foxglove-layout.json)")
    return lines


async def run_configured(config_path: Path, cycles: int | None,
                         live: int | None = None) -> dict[str, Any]:
    """Against the drivers on the bus: serve ctl verbs; with ``cycles``, start at once and
    return once they are done."""
    from cellctl.live import override_port
    from cellctl.settings import load_settings
    from cellctl.supervisor import load_policy, serve

    cfg = override_port(cfgmod.load(config_path), live)
    policy = load_policy(load_settings(cfg))
    stop = asyncio.Event()
    if cycles is None:
        return await serve(cfg, policy, stop=stop)

    from cellctl.commands import CommandServer
    from cellctl.core.progress import Bar
    from cellctl.supervisor import build

    with open_session(cfg.bus) as session:
        sup = build(cfg, session, policy)
        async with sup:
            server = CommandServer(session, sup)
            bar = Bar("cycles", cycles).__enter__()
            sup.event_hooks.append(lambda e: bar.advance(note=str(e.get("outcome", "")))
                                   if e.get("kind") == "cycle" else None)
            try:
                await sup.wait_devices(timeout=sup.settings.supervisor.ready_timeout)
                status = await sup.run_cycles(cycles)
            finally:
                bar.close()
                server.close()
    return {"status": status}


def main(config: Path | None, cycles: int | None, rate: float, seed: int, model: Path | None,
         data_dir: Path, demos: int, inconsistent: float, as_json: bool,
         teacher: str = EmbeddedOptions.teacher, live: int | None = None) -> None:
    import typer

    cell_log.configure(level="warning" if config is None else "info")
    if config is not None:
        result = asyncio.run(run_configured(config, cycles, live))
        typer.echo(json.dumps(result.get("status", result), indent=2, default=str))
        return
    opts = EmbeddedOptions(cycles=cycles or 10, rate=rate, seed=seed, model=model,
                           data_dir=data_dir, demos=demos, inconsistent=inconsistent,
                           teacher=teacher,
                           overrides={} if live is None else {"live": {"port": live}})

    def echo(msg: str) -> None:
        if not as_json:
            typer.echo(msg, err=True)

    from cellctl.core.progress import Bar

    bar = Bar("cycles", opts.cycles)
    with contextlib.suppress(KeyboardInterrupt), bar if not as_json else contextlib.nullcontext():
        result = asyncio.run(run_embedded(
            opts, echo, on_cycle=None if as_json else
            lambda e: bar.advance(note=str(e.get("outcome", "")))))
        if as_json:
            typer.echo(json.dumps(result, indent=2, default=str))
        else:
            for line in summary_lines(result):
                typer.echo(line)
        return
    raise CellError("interrupted: motion was aborted and the recording closed")


def register(app: Any) -> None:
    import typer

    @app.command("run")
    def run(
        config: Path | None = typer.Option(None, "--config", help="cell TOML config: run "
                                           "against the drivers on the bus (the service); "
                                           "without it, the embedded simulated cell"),
        cycles: int | None = typer.Option(None, "--cycles", min=1, help="cycles to run (embedded "
                                          "default 10; with --config: start at once, exit after)"),
        rate: float = typer.Option(EmbeddedOptions.rate, "--rate", help="embedded: sim time / "
                                   "wall time (higher: the hand bridge falls behind)"),
        seed: int = typer.Option(0, "--seed", help="embedded: world and teacher seed"),
        model: Path | None = typer.Option(None, "--model", help="embedded: a trained model "
                                          "directory instead of the cached default"),
        data_dir: Path = typer.Option(Path("runs"), "--data-dir", help="embedded: recordings, "
                                      "demonstrations and the cached default model"),
        demos: int = typer.Option(EmbeddedOptions.demos, "--demos", help="embedded: "
                                  "demonstrations the sim teacher gives when the default model "
                                  "is trained"),
        teacher: str = typer.Option(EmbeddedOptions.teacher, "--teacher", help="embedded: "
                                    "first-use demonstrations 'direct' (the sim teacher's "
                                    "grasps on rendered scenes, seconds) or 'teleop' (through "
                                    "the teleop topic and `cellctl teach`, minutes)"),
        inconsistent: float = typer.Option(0.06, "--inconsistent", help="embedded: share of "
                                           "inconsistent demonstrations"),
        as_json: bool = typer.Option(False, "--json", help="print the result as JSON"),
        live: int | None = typer.Option(None, "--live", metavar="PORT", help="serve the "
                                        "recorded channels live to Foxglove on "
                                        "ws://127.0.0.1:PORT (overrides [live] port; 0 = off)"),
    ) -> None:
        """Run the cell: the embedded simulated cell by default, or --config for a real one."""
        main(config, cycles, rate, seed, model, data_dir, demos, inconsistent, as_json, teacher,
             live)
