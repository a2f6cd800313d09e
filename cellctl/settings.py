"""Settings of the supervisor, recorder, cell layout and policy: the ``[supervisor]``,
``[recorder]``, ``[layout]`` and ``[policy]`` TOML sections, parsed from ``Config.extra``.

Every field carries the reason for its default; every error names ``section.field``.
Times are seconds of the cell's clock (sim seconds under an accelerated sim clock), lengths mm,
pressures raw tactile counts (the ReFlex TakkTile sensors saturate at 127).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cellctl.core.config import Config, build
from cellctl.core.errors import ConfigError
from cellctl.core.limits import TACTILE_SATURATION, THRESHOLD_FLOOR


def _positive(name: str, value: Any, *, allow_zero: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (value == 0 and not allow_zero):
        raise ConfigError(f"{name} must be a {'non-negative' if allow_zero else 'positive'} "
                          f"number, got {value!r}", field=name)


def _vec(name: str, value: Any, n: int) -> tuple[float, ...]:
    if (not isinstance(value, (list, tuple)) or len(value) != n
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                       and math.isfinite(v) for v in value)):
        raise ConfigError(f"{name} must be a list of {n} finite numbers, got {value!r}",
                          field=name)
    return tuple(float(v) for v in value)


@dataclass
class SupervisorSettings:
    # per-state timeouts (s): a state that takes longer is a fault with motion stopped. Sized
    # for a Denso at 250 mm/s over the ~1 m cell and a 4 s close, with margin.
    capture_timeout: float = 10.0
    predict_timeout: float = 5.0
    approach_timeout: float = 20.0
    close_timeout: float = 10.0
    lift_timeout: float = 10.0
    place_timeout: float = 30.0
    verify_timeout: float = 10.0
    stopping_timeout: float = 20.0
    # hard per-sensor pressure ceiling (raw counts) sent with every close and watched by the
    # supervisor: never exceeded whatever the model predicts (below the 127 saturation, so a
    # saturated sensor still counts as over)
    pressure_ceiling: float = 100.0
    # second line: spt above the predicted threshold by more than this (counts) while the
    # bridge still reports closing means the edge did not stop; covers the 40 Hz overshoot
    watch_grace: float = 8.0
    # during a close, no tactile sample for this long (s) means the hand or its bridge froze:
    # liveliness only notices a frozen peer at lease expiry (10 s), far too late for a close
    tactile_stale: float = 0.5
    # lowest threshold sent to the bridge (counts): below the floor sensor offsets (~±3) trigger
    # a stop (cellctl.core.limits); a plant may raise it for a noisier hand, never lower it
    min_threshold: float = THRESHOLD_FLOOR
    # finger flex speed while free / once contact is seen (rad/s); slower final speed bounds
    # the overshoot between two 25 ms tactile samples
    close_speed: float = 1.0
    close_final_speed: float = 0.3
    # the bridge gives up closing after this long without reaching a threshold (s)
    close_give_up: float = 4.0
    # TCP speeds (mm/s): free moves, the final linear approach and lift, the carry
    move_speed: float = 250.0
    approach_speed: float = 80.0
    carry_speed: float = 200.0
    # refuse an out-of-distribution state (state-space one-class SVM score < 0) instead of
    # only logging it: the cell then faults and waits for a person
    refuse_out_of_distribution: bool = False
    # after this many failed cycles in a row the cell faults instead of retrying forever
    max_consecutive_failures: int = 3
    # wait this long at start-up for all three devices before telling systemd READY anyway (s)
    ready_timeout: float = 30.0
    # deadline for the stop commands sent on abort/fault (s): short, the arm must halt now
    stop_deadline: float = 1.0
    # mm an arm's reported arrival may lie from its target before the move counts as failed:
    # a Denso repeats to hundredths of a mm, so this only catches a wrong tool, a lost
    # calibration or a collision the arm did not flag; well below the ~20 mm by which the open
    # fingers clear a head (a grasp that far off closes on the wrong spot)
    position_tolerance: float = 5.0
    # the grip guard while holding (end of a successful close → the release opens the hand):
    # a sensor at or over pressure_ceiling for this many consecutive 40 Hz samples is a grip
    # pressing too hard (2, as the second line: one sample can be noise or the edge's own)
    hold_debounce: int = 2
    # rad each relief opens a finger over the ceiling by: 0.5–3.4 mm at its sensors (17–112 mm
    # from the knuckle), up to ~10 counts on a head's root at ~3 counts/mm, so 1–3 steps bring a
    # squeeze back from saturation (127); small enough that the head stays held (the sim world
    # counts a finger opened by more than 0.05 rad in one command as letting go)
    hold_relief_step: float = 0.03
    # rad a finger may be opened by in all while holding (5 steps); still over the ceiling
    # after it, the cell faults: a squeeze that does not yield to opening is a stuck sensor or
    # something pressing from outside, and opening further would drop the head
    hold_relief_max: float = 0.15
    # tactile samples (40 Hz: 150 ms) a relief is given to take effect before the next step:
    # the ReFlex hand node applies a command 40–130 ms after it is sent
    hold_relief_settle: int = 6

    def __post_init__(self) -> None:
        for name in ("capture_timeout", "predict_timeout", "approach_timeout", "close_timeout",
                     "lift_timeout", "place_timeout", "verify_timeout", "stopping_timeout",
                     "watch_grace", "tactile_stale", "min_threshold", "close_speed",
                     "close_final_speed",
                     "close_give_up", "move_speed", "approach_speed", "carry_speed",
                     "ready_timeout", "stop_deadline", "position_tolerance",
                     "hold_relief_step", "hold_relief_max"):
            _positive(name, getattr(self, name))
        for name, lo in (("hold_debounce", 1), ("hold_relief_settle", 0)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                raise ConfigError(f"{name} must be an integer >= {lo} (tactile samples), got "
                                  f"{v!r}", field=name)
        if self.hold_relief_step > self.hold_relief_max:
            raise ConfigError(f"hold_relief_step {self.hold_relief_step} rad is larger than "
                              f"hold_relief_max {self.hold_relief_max} rad: no relief could be "
                              "sent; make the step smaller or the total larger",
                              field="hold_relief_step")
        if self.hold_relief_max > 1.0:
            raise ConfigError(f"hold_relief_max {self.hold_relief_max} rad would open the "
                              "fingers far enough to drop the head (over 1 rad); keep it at "
                              "most 1.0", field="hold_relief_max")
        _positive("pressure_ceiling", self.pressure_ceiling)
        if self.pressure_ceiling > TACTILE_SATURATION:
            raise ConfigError(f"pressure_ceiling {self.pressure_ceiling} is above the sensor "
                              f"saturation ({TACTILE_SATURATION:.0f} counts) and could never "
                              "be seen; set it lower", field="pressure_ceiling")
        if self.min_threshold < THRESHOLD_FLOOR:
            raise ConfigError(f"min_threshold {self.min_threshold} is below the threshold floor "
                              f"({THRESHOLD_FLOOR:.0f} counts): sensor offsets would end a close "
                              "at the first touch; set it to at least the floor",
                              field="min_threshold")
        if self.min_threshold >= self.pressure_ceiling:
            raise ConfigError("min_threshold must be below pressure_ceiling",
                              field="min_threshold")
        if not isinstance(self.refuse_out_of_distribution, bool):
            raise ConfigError("refuse_out_of_distribution must be true or false",
                              field="refuse_out_of_distribution")
        if (not isinstance(self.max_consecutive_failures, int)
                or isinstance(self.max_consecutive_failures, bool)
                or self.max_consecutive_failures < 1):
            raise ConfigError("max_consecutive_failures must be an integer >= 1",
                              field="max_consecutive_failures")

    def timeout(self, state: str) -> float:
        name = "close" if state == "close_until_threshold" else state
        return float(getattr(self, f"{name}_timeout"))


@dataclass
class LayoutSettings:
    # where lettuces lie, base frame mm [x_min, x_max, y_min, y_max] (cell convention)
    pick_area: list[float] = field(default_factory=lambda: [400.0, 700.0, -250.0, 150.0])
    # drop point on the table (mm)
    place_point: list[float] = field(default_factory=lambda: [550.0, 480.0, 0.0])
    # verify looks for the lettuce within this radius of the place point (mm)
    place_radius: float = 150.0
    # home TCP position (mm), tool pointing down; out of the camera's way over the table edge
    home_position: list[float] = field(default_factory=lambda: [350.0, 100.0, 450.0])
    # pre-grasp distance above p along -d1 (mm): the final approach is a straight line
    pregrasp_height: float = 120.0
    # lift p this far up (+z, mm) before carrying, so the lettuce clears its neighbours
    lift_height: float = 150.0
    # release with the lettuce's bottom this far above the place point (mm): the TCP goes to
    # place z + grasp height p_z + this, since the held lettuce hangs p_z below the palm
    place_height: float = 30.0
    # the hand's reach below the palm (mm): knuckle → fingertip length, and the knuckles'
    # largest distance from the TCP in the palm plane (ReFlex-like sim hand: 120 mm fingers,
    # knuckles 45 mm along the closing axis and 25 mm across → 51.5 mm). Closed around a head
    # the fingertips can hang further below the palm than the head's bottom (measured in the
    # sim: up to 40 mm below the table plane at the grasp), so the release height clears
    # max(p_z, the fingers' reach) — a bound that holds for any flex the close ended at
    finger_length: float = 120.0
    palm_radius: float = 51.5
    # verify: the lettuce counts as still in the pick area if an object lies within this many
    # mm of where it was (the state's x_a, y_a), so a newly arrived lettuce elsewhere is not it
    pick_radius: float = 90.0
    # the scene: pixels at least this high above the table (mm) belong to an object that the
    # pick area keeps whole (Kinect v2 depth noise is a few mm at ~1 m)
    min_object_height: float = 12.0
    # success needs the lettuce found at the place area (off for a conveyor that carries it)
    require_at_place: bool = True

    def __post_init__(self) -> None:
        a = _vec("pick_area", self.pick_area, 4)
        if not (a[0] < a[1] and a[2] < a[3]):
            raise ConfigError("pick_area must be [x_min, x_max, y_min, y_max] with min < max",
                              field="pick_area")
        self.pick_area = list(a)
        self.place_point = list(_vec("place_point", self.place_point, 3))
        self.home_position = list(_vec("home_position", self.home_position, 3))
        for name in ("place_radius", "pregrasp_height", "lift_height", "place_height",
                     "pick_radius", "min_object_height", "finger_length"):
            _positive(name, getattr(self, name))
        _positive("palm_radius", self.palm_radius, allow_zero=True)
        if not isinstance(self.require_at_place, bool):
            raise ConfigError("require_at_place must be true or false", field="require_at_place")


@dataclass
class RecorderSettings:
    # record every cycle to MCAP (off only for benchmarks of the bare loop)
    enabled: bool = True
    # where recordings go; relative paths are under [cell] data_dir/<cell_id>/
    directory: str = "recordings"
    # start a new file past this size (bytes): keeps files small enough to copy and open
    max_bytes: int = 512 * 1024 * 1024
    # ... or after this many cycles (0 = no cycle limit)
    max_cycles: int = 200
    # target uncompressed chunk size (bytes); every cycle end also closes the chunk
    chunk_size: int = 4 * 1024 * 1024
    # "zstd", "lz4" or "none"
    compression: str = "zstd"
    # depth and colour images of every capture (the bulk of the file)
    images: bool = True
    # salvage crashed recordings left in the directory when the recorder starts
    recover_on_start: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError("enabled must be true or false", field="enabled")
        if not isinstance(self.directory, str) or not self.directory:
            raise ConfigError("directory must be a non-empty path", field="directory")
        for name in ("max_bytes", "max_cycles", "chunk_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ConfigError(f"{name} must be a non-negative integer", field=name)
        if self.max_bytes < 1024 * 1024:
            raise ConfigError("max_bytes must be at least 1 MiB (one depth frame is 434 kB)",
                              field="max_bytes")
        if self.compression not in ("zstd", "lz4", "none"):
            raise ConfigError("compression must be zstd, lz4 or none", field="compression")


@dataclass
class PolicySettings:
    # the trained policy artifact directory (policies.policy.Policy.load); relative to the
    # config file's working directory; "" = the caller supplies a policy
    model: str = ""
    # expected model checksum; "" accepts any (the loaded checksum is logged and recorded)
    checksum: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.model, str):
            raise ConfigError("model must be a path string", field="model")
        if not isinstance(self.checksum, str):
            raise ConfigError("checksum must be a string", field="checksum")


@dataclass
class Settings:
    supervisor: SupervisorSettings = field(default_factory=SupervisorSettings)
    layout: LayoutSettings = field(default_factory=LayoutSettings)
    recorder: RecorderSettings = field(default_factory=RecorderSettings)
    policy: PolicySettings = field(default_factory=PolicySettings)


_SECTIONS: dict[str, type] = {"supervisor": SupervisorSettings, "layout": LayoutSettings,
                              "recorder": RecorderSettings, "policy": PolicySettings}


def from_extra(extra: dict[str, Any]) -> Settings:
    """Parse our sections out of ``Config.extra`` (other sections are left to their owners)."""
    out = Settings()
    for name, cls in _SECTIONS.items():
        if name in extra:
            setattr(out, name, build(cls, extra[name], name))
    return out


def load_settings(cfg: Config) -> Settings:
    return from_extra(cfg.extra)


def recording_dir(config: Config, settings: Settings) -> Path:
    """Where this cell's recordings go: ``[recorder] directory``, relative to
    ``<[cell] data_dir>/<cell_id>/`` (logs are per cell and per run, gathered centrally)."""
    d = Path(settings.recorder.directory)
    return d if d.is_absolute() else Path(config.cell.data_dir) / config.cell.cell_id / d
