"""Configuration of the simulated world (``[sim]`` section of a cell config).

Every field carries the reason for its default; every bad value is a ConfigError naming
``sim.<table>.<field>``. Units: mm, rad, s, kg, N, raw tactile counts.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from cellctl.core.errors import ConfigError
from cellctl.core.limits import TACTILE_SATURATION
from drivers.sim.depth_noise import DepthNoise

T = TypeVar("T")


def _num(section: str, name: str, value: Any, lo: float | None = None,
         hi: float | None = None, strict_lo: bool = False) -> None:
    where = f"sim.{section}.{name}" if section else f"sim.{name}"
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ConfigError(f"{where} must be a finite number, got {value!r}",
                          field=where)
    if lo is not None and (value <= lo if strict_lo else value < lo):
        op = ">" if strict_lo else ">="
        raise ConfigError(f"{where} must be {op} {lo}, got {value}",
                          field=where)
    if hi is not None and value > hi:
        raise ConfigError(f"{where} must be <= {hi}, got {value}",
                          field=where)


def _range(section: str, name: str, value: Any, lo: float, hi: float) -> tuple[float, float]:
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise ConfigError(f"sim.{section}.{name} must be a [min, max] pair, got {value!r}",
                          field=f"sim.{section}.{name}")
    for v in value:
        _num(section, name, v, lo, hi)
    if value[0] > value[1]:
        raise ConfigError(f"sim.{section}.{name} min {value[0]} is above max {value[1]}",
                          field=f"sim.{section}.{name}")
    return float(value[0]), float(value[1])


@dataclass
class LettuceRanges:
    # head length along the major axis, mm (romaine/iceberg heads on a line: ~170–320 mm)
    length: tuple[float, float] = (170.0, 320.0)
    # footprint width as a share of the length (paper's batch: fairly elongated heads)
    width_ratio: tuple[float, float] = (0.45, 0.75)
    # maximum height above the table, mm (at the root side)
    height: tuple[float, float] = (70.0, 150.0)
    # how much narrower the root end is than the leaf end (0 = symmetric footprint); from 0.1
    # some heads' ends look alike from above (loose outer leaves at the root)
    root_narrowing: tuple[float, float] = (0.1, 0.45)
    # how much taller the root end is than the leaf end (0 = symmetric profile); down to 0 for
    # some heads (lumpy tops, loose leaves standing up at the leaf end): the ends are ambiguous
    root_rise: tuple[float, float] = (0.0, 0.5)
    # head mass, kg: the 0.3–0.7 kg for market heads. Source checked: USDA National
    # Nutrient Database for Standard Reference (Legacy), NDB 11253 "Lettuce, green leaf, raw":
    # "head 360 g" (ndb.nal.usda.gov); the same database's iceberg (medium head ~539 g) and
    # romaine (head ~626 g) portions are quoted from memory, not re-checked. The paper's batch
    # looks like mid-size iceberg/romaine. Drawn, not integrated from the volume: the sim's
    # volumes span 13× while real masses span ~2×
    mass: tuple[float, float] = (0.3, 0.7)
    # share of a head's place in the mass range set by its visible size (volume rank); the rest
    # is density nobody sees (air pockets, water content). Swept: bench/bench_testbed.py
    mass_visible: float = 0.6
    # compliance: raw counts per mm of finger penetration at the root end (stiff core)
    root_stiffness: tuple[float, float] = (2.4, 3.6)
    # … and at the leaf end (spread leaves give way); always well below the root
    leaf_stiffness: tuple[float, float] = (0.7, 1.2)
    # share of a head's stiffness set by its density (denser heads are firmer); the rest is
    # unseen (turgor, variety)
    stiffness_from_density: float = 0.5
    # per-sensor raw count above which the leaves bruise at once (a damage limit per head)
    damage_limit: tuple[float, float] = (70.0, 95.0)
    # share of a head's place in the damage range set by its visible size (the volume rank the
    # mass uses: bigger heads have thicker outer leaves); the rest is unseen (turgor, variety).
    # Swept, not anchored (0 = wholly unseen, the bed before 2026-12-15 08:00)
    damage_visible: float = 0.5
    # per-head factor on the pad↔leaf friction (wet or dry, waxy or not)
    friction_scale: tuple[float, float] = (0.8, 1.2)
    # share of a head's place in the friction range set by how it looks: a head taller than
    # its footprint makes it (compact, smooth wrapped leaves) grips worse than a flat, open one
    # whose crinkled leaves the pads bite into; the rest is unseen (wet or dry, waxy or not).
    # Swept, not anchored (0 = wholly unseen, the bed before 2026-12-15 08:00)
    friction_visible: float = 0.5
    # amplitude of the random lumps on the outline and surface, share of the size
    lumpiness: float = 0.05

    def __post_init__(self) -> None:
        s = "lettuce"
        self.length = _range(s, "length", self.length, 20.0, 1000.0)
        self.width_ratio = _range(s, "width_ratio", self.width_ratio, 0.1, 1.0)
        self.height = _range(s, "height", self.height, 10.0, 500.0)
        self.root_narrowing = _range(s, "root_narrowing", self.root_narrowing, 0.0, 0.8)
        self.root_rise = _range(s, "root_rise", self.root_rise, 0.0, 0.9)
        self.mass = _range(s, "mass", self.mass, 0.01, 20.0)
        _num(s, "mass_visible", self.mass_visible, 0.0, 1.0)
        self.root_stiffness = _range(s, "root_stiffness", self.root_stiffness, 0.01, 100.0)
        self.leaf_stiffness = _range(s, "leaf_stiffness", self.leaf_stiffness, 0.01, 100.0)
        _num(s, "stiffness_from_density", self.stiffness_from_density, 0.0, 1.0)
        self.damage_limit = _range(s, "damage_limit", self.damage_limit, 1.0,
                                   TACTILE_SATURATION)
        self.friction_scale = _range(s, "friction_scale", self.friction_scale, 0.05, 5.0)
        _num(s, "damage_visible", self.damage_visible, 0.0, 1.0)
        _num(s, "friction_visible", self.friction_visible, 0.0, 1.0)
        _num(s, "lumpiness", self.lumpiness, 0.0, 0.3)


@dataclass
class TactileConfig:
    # per-sensor fixed offset σ, raw counts (TakkTile reads near zero, sometimes negative).
    # Anchor for the noise below: Tenzer, Jentoft & Howe, "The Feel of MEMS Barometers", IEEE
    # Robotics & Automation Magazine 21(3), 2014: TakkTile noise < 0.01 N, linearity < 1 %.
    # 0.7 counts × newton_per_count (0.1) = 0.07 N: seven times the bare sensor's, for the
    # pad and the finger's own vibration (not anchored; the sensor's range is not either:
    # the 127 saturation is a public ReFlex simulation's)
    offset_sigma: float = 1.5
    # per-sample noise σ, raw counts
    noise_sigma: float = 0.7
    # ADC saturation, raw counts (a public ReFlex simulation uses 127)
    saturation: float = TACTILE_SATURATION
    # a sensor reports contact above this many counts over its offset
    contact_threshold: float = 4.0
    # normal force per raw count on one sensor, N (couples pressure to grip force)
    newton_per_count: float = 0.1
    # a finger stops advancing when its summed force reaches this, N (motor effort balance)
    stall_force: float = 40.0
    # friction coefficient finger pad ↔ lettuce at the root end and the leaf end (leaves tear
    # and slide: much less grip there)
    friction_root: float = 0.9
    friction_leaf: float = 0.18
    # the lift holds when the friction capacity exceeds weight × this (dynamic load of lifting)
    hold_margin: float = 1.1
    # lever (mm) over which an off-centre grasp's gravity torque doubles the needed grip; the
    # spread of the contacts along the head (preshape) adds to it
    torque_lever: float = 80.0
    # leaves compact under a squeeze: stiffness doubles at this penetration, mm
    compaction_depth: float = 20.0
    # a finger sunk this deep into the leaves sits in a pocket whose wall faces it (the
    # contact normal turns halfway toward the finger's push), mm — compliance helps the grip
    embed_depth: float = 6.0
    # a head on the table slides up to this far along the closing axis to balance the fingers
    # against the thumb (self-centring of a grasp), mm; beyond it the grasp stays off-centre
    max_slide: float = 25.0
    # seconds between hand samples (ReFlex firmware: 25 ms); lower only to run sim faster
    period: float = 0.025
    # bruising from pressure held over time: a sensor above this share of the head's damage
    # limit adds (pressure − share·limit)·dt to the head's dose; no public figure for leaves
    # (swept: bench/bench_testbed.py). 1 = only the instant limit bruises
    bruise_share: float = 0.85
    # … and the head bruises once that dose passes this many count·s (30 ≈ one sensor held
    # 4 counts over the share through the supervisor's ~7 s lift, carry and place)
    bruise_dose: float = 30.0
    # leaves relax under a held squeeze: the grip's friction capacity falls by this share
    # (approached with relax_time) while a head is carried, so a marginal grip slips in the
    # carry, not only at lift-off (stress relaxation of plant tissue: tens of % in seconds;
    # swept)
    relax_share: float = 0.2
    relax_time: float = 1.5
    # how far a fingertip may press below the table surface before the arm's protective stop,
    # mm: the ReFlex fingers have a compliant flexure between proximal and distal links and
    # silicone pads, so a fingertip grazing the table gives instead of stopping the arm
    tip_give: float = 8.0

    def __post_init__(self) -> None:
        s = "tactile"
        for name in ("offset_sigma", "noise_sigma", "contact_threshold", "max_slide"):
            _num(s, name, getattr(self, name), 0.0, 100.0)
        _num(s, "saturation", self.saturation, 1.0, 65535.0)
        for name in ("newton_per_count", "stall_force", "embed_depth", "compaction_depth",
                     "friction_root", "friction_leaf", "hold_margin", "torque_lever", "period"):
            _num(s, name, getattr(self, name), 0.0, None, strict_lo=True)
        if self.period > 1.0:
            raise ConfigError("sim.tactile.period must be <= 1 s", field="sim.tactile.period")
        _num(s, "bruise_share", self.bruise_share, 0.0, 1.0, strict_lo=True)
        _num(s, "relax_share", self.relax_share, 0.0, 0.9)
        for name in ("bruise_dose", "relax_time"):
            _num(s, name, getattr(self, name), 0.0, None, strict_lo=True)
        _num(s, "tip_give", self.tip_give, 0.0, 50.0)


@dataclass
class ArmLimits:
    # TCP speed limit, mm/s (commands above it are clamped, as the controller does)
    max_speed: float = 1000.0
    # tool rotation speed limit, rad/s
    max_rot_speed: float = 2.0
    # horizontal reach from the base axis, mm (Denso VS-087: ~905 mm)
    reach: float = 905.0
    # minimum horizontal radius, mm (the arm cannot fold onto its own base)
    min_radius: float = 150.0
    # highest TCP, mm
    z_max: float = 1000.0
    # the TCP and fingertips must stay above this, mm (table surface z = 0)
    z_floor: float = 0.0
    # home pose TCP, mm (tool pointing down): off the pick area, out of the way of the camera
    home: tuple[float, float, float] = (350.0, 100.0, 450.0)

    def __post_init__(self) -> None:
        s = "arm"
        for name in ("max_speed", "max_rot_speed", "reach", "z_max"):
            _num(s, name, getattr(self, name), 0.0, None, strict_lo=True)
        _num(s, "min_radius", self.min_radius, 0.0, self.reach)
        _num(s, "z_floor", self.z_floor, -100.0, 100.0)
        if not isinstance(self.home, (tuple, list)) or len(self.home) != 3:
            raise ConfigError("sim.arm.home must be [x, y, z] mm", field="sim.arm.home")
        for v in self.home:
            _num(s, "home", v)
        self.home = (float(self.home[0]), float(self.home[1]), float(self.home[2]))


def _build(cls: type[T], data: Any, section: str) -> T:
    if isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise ConfigError(f"[sim.{section}] must be a table", field=f"sim.{section}")
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown field sim.{section}.{unknown[0]}; known: {sorted(names)}",
                          field=f"sim.{section}.{unknown[0]}")
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
    try:
        return cls(**kw)
    except ConfigError:
        raise
    except (TypeError, ValueError) as err:
        raise ConfigError(f"[sim.{section}]: {err}", field=f"sim.{section}") from err


@dataclass
class WorldConfig:
    # seed of scene placement, sensor noise and everything random per run (reproducible runs)
    seed: int = 0
    # seed of the teaching batch's lettuce shapes (the same heads across runs)
    batch_seed: int = 1
    # number of distinct heads in the teaching batch (paper: 20)
    n_lettuces: int = 20
    # seed and size of the unseen test batch (paper: 14 heads, 5 grasps each)
    test_batch_seed: int = 2
    test_n_lettuces: int = 14
    # which batch new scenes draw from: "teach" or "test"
    batch: str = "teach"
    # pick area (x_min, x_max, y_min, y_max), mm: where the head's centre is placed
    pick_area: tuple[float, float, float, float] = (400.0, 700.0, -250.0, 150.0)
    # keep the whole footprint inside the pick area when placing (else only the centre)
    footprint_inside: bool = False
    # place point, mm: where a carried head is released
    place_point: tuple[float, float, float] = (550.0, 480.0, 0.0)
    # a head released within this xy distance of the place point counts as placed, mm
    place_radius: float = 150.0
    # the table the camera sees (x_min, x_max, y_min, y_max), mm; the gripper is drawn only
    # over it (home at x = 350 is off the table, as the paper's start pose is out of view)
    table_area: tuple[float, float, float, float] = (380.0, 1000.0, -400.0, 700.0)
    # colour image size, px (Kinect v2 colour is 1920×1080; half keeps frames small)
    color_size: tuple[int, int] = (960, 540)
    # JPEG quality of the colour image
    jpeg_quality: int = 80
    lettuce: LettuceRanges = field(default_factory=LettuceRanges)
    tactile: TactileConfig = field(default_factory=TactileConfig)
    arm: ArmLimits = field(default_factory=ArmLimits)
    # Kinect v2 depth artefacts (see drivers/sim/depth_noise.py)
    noise: DepthNoise = field(default_factory=DepthNoise)

    def __post_init__(self) -> None:
        for name in ("seed", "batch_seed", "test_batch_seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"sim.{name} must be an integer >= 0, got {v!r}",
                                  field=f"sim.{name}")
        for name in ("n_lettuces", "test_n_lettuces"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 10000:
                raise ConfigError(f"sim.{name} must be an integer in 1..10000, got {v!r}",
                                  field=f"sim.{name}")
        if self.batch not in ("teach", "test"):
            raise ConfigError(f"sim.batch must be 'teach' or 'test', got {self.batch!r}",
                              field="sim.batch")
        for name in ("pick_area", "table_area"):
            v = getattr(self, name)
            if (not isinstance(v, (tuple, list)) or len(v) != 4
                    or not all(isinstance(a, (int, float)) and np.isfinite(a) for a in v)
                    or not (v[0] < v[1] and v[2] < v[3])):
                raise ConfigError(f"sim.{name} must be [x_min, x_max, y_min, y_max] mm with "
                                  f"min < max, got {v!r}", field=f"sim.{name}")
            setattr(self, name, tuple(float(a) for a in v))
        p = self.place_point
        if (not isinstance(p, (tuple, list)) or len(p) != 3
                or not all(isinstance(a, (int, float)) and np.isfinite(a) for a in p)):
            raise ConfigError(f"sim.place_point must be [x, y, z] mm, got {p!r}",
                              field="sim.place_point")
        self.place_point = (float(p[0]), float(p[1]), float(p[2]))
        _num("", "place_radius", self.place_radius, 0.0, None, strict_lo=True)
        c = self.color_size
        if (not isinstance(c, (tuple, list)) or len(c) != 2
                or not all(isinstance(a, int) and 16 <= a <= 4096 for a in c)):
            raise ConfigError(f"sim.color_size must be [width, height] px in 16..4096, got {c!r}",
                              field="sim.color_size")
        self.color_size = (int(c[0]), int(c[1]))
        if not isinstance(self.jpeg_quality, int) or not 1 <= self.jpeg_quality <= 100:
            raise ConfigError("sim.jpeg_quality must be an integer in 1..100",
                              field="sim.jpeg_quality")
        self.lettuce = _build(LettuceRanges, self.lettuce, "lettuce")
        self.tactile = _build(TactileConfig, self.tactile, "tactile")
        self.arm = _build(ArmLimits, self.arm, "arm")
        self.noise = _build(DepthNoise, self.noise, "noise")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> WorldConfig:
        """From the ``[sim]`` TOML table (nested ``[sim.lettuce]``, ``[sim.tactile]``,
        ``[sim.arm]``, ``[sim.noise]``); unknown fields are refused by name."""
        if not isinstance(data, dict):
            raise ConfigError("[sim] must be a table", field="sim")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"unknown field sim.{unknown[0]}; known: {sorted(names)}",
                              field=f"sim.{unknown[0]}")
        kw: dict[str, Any] = {k: (tuple(v) if isinstance(v, list) else v)
                              for k, v in data.items()}
        try:
            return cls(**kw)
        except ConfigError:
            raise
        except (TypeError, ValueError) as err:
            raise ConfigError(f"[sim]: {err}", field="sim") from err
