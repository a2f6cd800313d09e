"""The simulated cell: one world model the three sim backends share, so what the camera sees,
what the tactile sensors feel and whether the lift holds come from the same lettuce.

Units: base frame, mm, rad, s (of the shared clock), kg, N, raw tactile counts. Table z = 0.

Model
-----
- **Lettuce** (``lettuce.py``): length 170–320 mm, width 0.45–0.75 of it, height 70–150 mm
  (half set by the footprint's size: bigger heads are taller); a height field over an
  ellipse-like footprint with elliptic cross-sections, the root end (+u, the direction
  ``truth.theta`` points) narrower by 25–45 % and taller by 25–50 % than the spread leaf end,
  small random lumps. Stiffness in raw counts per mm of penetration rises from the leaf end
  (0.7–1.2) to the root (2.4–3.6) and doubles at 20 mm of compaction; damage limit 70–95 counts
  on any one sensor; mass = integrated volume × bulk density 160–240 kg/m³ (≈0.1–0.8 kg),
  centre of mass toward the denser root. A batch of distinct heads per seed (teach: 20,
  test: 14, separate seeds, as in the paper).
- **Camera** (``render.py``): rays of ``policies.camera.CameraModel`` (Kinect v2 depth
  intrinsics, 512×424, mounted 1100 mm above the table) cast onto the table and the height
  field; the gripper drawn as a 60 mm disc 140 mm above the TCP when it is over the table
  (home, x = 350, is off the table and out of the picture); ``DepthNoise`` adds noise
  growing with range and incidence angle (Fankhauser et al. 2015), dropouts, holes and
  flying pixels. The reference image is the empty table with its own noise. Colour: 960×540
  JPEG from a co-located camera with Kinect v2 colour intrinsics (fx 1081 px at 1920), a
  green head (paler at the root) on a grey table.
- **Arm** (``arm.py``): straight-line moves at ≤ 1000 mm/s and ≤ 2 rad/s, workspace limits
  (reach 905 mm, radius ≥ 150 mm, z ≤ 1000 mm), a protective stop on a limit at once or where
  the TCP/fingertips would pass below the table; a stopped arm refuses moves until reset.
- **Hand** (``hand.py``): three rigid fingers pivoting at knuckles 45 mm either side of the
  palm (flex 0 = splayed 1.2 rad outward, flex 1.2 = straight down), 9 sensors each at the
  ReFlex positions; flex at a commanded velocity or toward a target; each sensor's pressure is
  stiffness(u)·d·(1 + d/20 mm) for its penetration d into the body (within z of the table at
  most 4·z: the rim lifts off it, so a sensor the rigid fingers sweep through the table comes
  back up pressing gradually, not by a leap); raw counts = offset (σ 1.5)
  + noise (σ 0.7) + pressure, rounded, clipped at 127; a finger stops advancing where its
  contact force (0.1 N per count) reaches a 40 N stall, so pressure keeps rising while a
  close lasts, and in every phase a finger pressed past its stall (the arm bringing it down
  onto a head, the head's slide pushing on it, the other fingers outpushing it) is
  back-driven open until its force is back at the stall; the stall check and the pressure
  are one computation (``_contact_at``), the head's slide included. A head on the table
  slides ≤ 25 mm along the closing axis until the fingers' push balances the thumb's
  (self-centring). One sample per 25 ms tick (ReFlex: 40 Hz).
- **Outcome**: when the arm is commanded up while the fingers touch the head, the grip is
  judged by a friction cone per contact: a contact with normal force N whose (effective)
  outward normal rises α above the horizontal lifts at most N·(μ·cos α − sin α) — fingers
  pressing on the top only push down; a finger sunk into the leaves sits in a pocket whose
  wall faces its motion (the normal turns toward it over 6 mm of depth). μ runs from 0.25 at
  the leaves to 0.9 at the root. Capacity = 2 × the weaker side (thumb vs fingers 1+2),
  against weight × 1.1 × (1 + lever/(80 mm + 2·contact spread)), lever = distance of the
  grasp from the centre of mass. Enough → the head moves rigidly with the gripper ("held");
  else it slips (stays, nudged a few mm). Any sensor above the damage limit bruises it.
  Opening the hand releases it: "placed" within 150 mm of the place point, else "dropped"
  where it is; the camera then renders it there.

Realism anchors: Kinect v2 depth error of a few mm near 1 m growing with range, zeros where
invalid, flying pixels on edges; ReFlex 40 Hz hand_state, 9 TakkTile per finger at 17–49 mm and
88–112 mm, offsets around 0, saturation at 127; Denso VS-087 reach ~905 mm.

Time: everything is a function of time on the shared clock (trajectories, joint commands);
nothing steps. Methods take ``t`` (default ``clock.now()``), so a test can drive the world with
explicit times or through the backends with a FakeClock. Same seed + same calls → same frames
and tactile streams (noise is keyed by frame number and tactile tick).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cellctl.core.clock import Clock, WallClock
from cellctl.core.errors import ConfigError
from drivers.messages import ArmState, DepthFrame, TactileSample
from drivers.sim.arm import ArmModel, Motion
from drivers.sim.config import WorldConfig
from drivers.sim.hand import N_FINGERS, N_SENSORS, HandGeometry, HandJoints
from drivers.sim.lettuce import Lettuce, LettucePose, make_batch
from drivers.sim.physics import balance_slide, dose_rate, relaxed_capacity
from drivers.sim.render import Renderer, SceneView
from drivers.sim.truth import Faults, GripEval, Peak, Truth
from policies.camera import CameraModel

Array = NDArray[np.float64]
G = 9.81  # m/s²
# A released head stays between the opening fingers, where the hand let go of it, until it can
# fall: no sensor presses it any more and none is in the way of its fall (World._fall_if_free).
# Dropping it at once moved it under the closed fingers (one sample up to 114 counts at every
# release); dropping it a fixed 0.1 s later moved it through fingertips still curled under its
# bulge when the release is 30 mm up (the supervisor's place_height): 40 → 85 counts in one
# sample, 103 in the fault harness, on a finger that was opening
STATES = ("none", "on_table", "held", "placed", "dropped")


class World:
    """One simulated cell (see the module docstring)."""

    def __init__(self, cfg: WorldConfig | None = None, clock: Clock | None = None,
                 camera: CameraModel | None = None) -> None:
        self.cfg = cfg or WorldConfig()
        self.clock: Clock = clock or WallClock()
        self.camera = camera or CameraModel()
        self.geometry = HandGeometry()
        c = self.cfg
        ss = np.random.SeedSequence([c.seed, 0x5EED])
        scene_ss, key_ss, off_ss = ss.spawn(3)
        self._scene_rng = np.random.default_rng(scene_ss)
        self._key = int(key_ss.generate_state(1)[0])
        self._offsets = np.random.default_rng(off_ss).normal(
            0.0, c.tactile.offset_sigma, (N_FINGERS, N_SENSORS))
        self.batches: dict[str, list[Lettuce]] = {
            "teach": make_batch(c.n_lettuces, c.batch_seed, c.lettuce),
            "test": make_batch(c.test_n_lettuces, c.test_batch_seed, c.lettuce),
        }
        self.batch_name = c.batch
        t = self.clock.now()
        self.arm = ArmModel(c.arm, t)
        self.joints = HandJoints(stall_force=c.tactile.stall_force)
        self.joints.reset(t)
        # hand commands the hand has been sent but not yet obeyed: (landing time, apply), in
        # the order sent (a hand node applies its commands in turn); see hand_command
        self._hand_pending: list[tuple[float, Callable[[float], None]]] = []
        self._hand_applying = False
        self.renderer = Renderer(self.camera, c.noise, c.color_size, c.jpeg_quality,
                                 texture_seed=c.seed)
        self.faults = Faults()
        self.scene = 0
        self.lettuce: Lettuce | None = None
        self._pose: LettucePose | None = None
        self._down_at: float | None = None  # a released head is on the table from then on
        self._falling = False  # released, still between the fingers (see _fall_if_free)
        self._attach: tuple[Array, float] | None = None  # (offset in tool frame, yaw offset)
        self.state = "none"
        self.bruised = False
        self.slipped = False
        self.peak_pressure = 0.0
        self.peak: Peak | None = None  # where and when peak_pressure was
        self.reading_peak: Peak | None = None  # the highest raw reading the hand reported
        self.scene_started = 0.0
        self.dose = 0.0  # count·s of bruising pressure so far this scene (physics.dose_rate)
        self._dose_t: float | None = None
        self._lifted_at: float | None = None
        # (δ mm, closing axis in the tool frame) of the slide a head had when lifted
        self._held_slide: tuple[float, Array] | None = None
        self.events: list[tuple[float, str, str]] = []
        self.last_grip: GripEval | None = None
        self._contact_cache: tuple[Any, Any] | None = None
        self._contact_at_memo: tuple[Any, Any] | None = None
        self._flex_cache: tuple[Any, Array, Array] | None = None
        self._frame_seq = 0
        self._reference: DepthFrame | None = None

    @classmethod
    def from_options(cls, options: dict[str, Any], clock: Clock | None = None) -> World:
        """From a ``[sim]`` config table (see drivers.sim.config.WorldConfig)."""
        opts = dict(options or {})
        cam = opts.pop("camera", None)
        camera = CameraModel.from_dict(cam) if cam is not None else None
        return cls(WorldConfig.from_dict(opts), clock, camera)

    def _t(self, t: float | None) -> float:
        return self.clock.now() if t is None else float(t)

    @property
    def period(self) -> float:
        return self.cfg.tactile.period

    # ------------------------------------------------------------------ scenes

    @property
    def batch(self) -> list[Lettuce]:
        return self.batches[self.batch_name]

    def use_batch(self, name: str) -> None:
        """Draw new scenes from the "teach" or the unseen "test" batch."""
        if name not in self.batches:
            raise ConfigError(f"batch must be one of {sorted(self.batches)}, got {name!r}",
                              field="sim.batch")
        self.batch_name = name

    def new_scene(self, lettuce_index: int | None = None, t: float | None = None,
                  pose: LettucePose | None = None) -> Truth:
        """A head (random from the batch, or ``lettuce_index``) at a random pose in the pick
        area; arm at home, hand open."""
        t = self._t(t)
        rng = self._scene_rng
        if lettuce_index is None:
            lettuce_index = int(rng.integers(len(self.batch)))
        if not 0 <= lettuce_index < len(self.batch):
            raise ConfigError(f"lettuce_index {lettuce_index} is outside the {self.batch_name} "
                              f"batch of {len(self.batch)}", field="lettuce_index")
        lt = self.batch[lettuce_index]
        x0, x1, y0, y1 = self.cfg.pick_area
        yaw = float(rng.uniform(-np.pi, np.pi))
        m = 0.0
        if self.cfg.footprint_inside:
            m = min(lt.length / 2, (x1 - x0) / 2 - 1, (y1 - y0) / 2 - 1)
        x = float(rng.uniform(x0 + m, x1 - m))
        y = float(rng.uniform(y0 + m, y1 - m))
        self.lettuce = lt
        self._pose = pose or LettucePose(x, y, yaw, 0.0)
        self._down_at = None
        self._falling = False
        self._attach = None
        self.state = "on_table"
        self.bruised = self.slipped = False
        self.peak_pressure = 0.0
        self.peak = self.reading_peak = None
        self.scene_started = t
        self.dose, self._dose_t, self._lifted_at = 0.0, None, None
        self._held_slide = None
        self.last_grip = None
        self.scene += 1
        self.events = [(t, "scene", f"lettuce {self.batch_name}[{lettuce_index}]")]
        self.arm.home(t)
        self.joints.reset(t)
        self._hand_pending.clear()
        return self.truth_at(t)

    def clear_scene(self, t: float | None = None) -> None:
        """Nothing on the table (e.g. before a reference capture in a real-like flow)."""
        self.lettuce, self._pose, self._attach, self.state = None, None, None, "none"
        self._falling = False

    # ------------------------------------------------------------------ poses

    @staticmethod
    def _tool_yaw(rot: Array) -> float:
        return float(np.arctan2(rot[1, 0], rot[0, 0]))

    def lettuce_pose(self, t: float | None = None) -> LettucePose | None:
        t = self._t(t)
        if self._pose is None:
            return None
        if self.state == "held" and self._attach is not None:
            pos, rot = self.arm.pose_at(t)
            off, dyaw = self._attach
            c = pos + rot @ off
            return LettucePose(float(c[0]), float(c[1]), self._tool_yaw(rot) + dyaw,
                               float(c[2]))
        if self._down_at is not None and t >= self._down_at and self._pose.z != 0.0:
            p = self._pose
            return LettucePose(p.x, p.y, p.yaw, 0.0)
        return self._pose

    # ------------------------------------------------------------------ contact physics

    def _static_key(self, t: float) -> object:
        """What the fingers' contact geometry depends on besides their flex, when it does not
        change with time (arm at rest), else None (see HandJoints.flex_at)."""
        if self.arm.moving(t):
            return None
        down = self._down_at is not None and t >= self._down_at
        return (self.scene, self.state, self.arm.seq, down)

    def _finger_state(self, t: float) -> tuple[Array, float]:
        key = (t, self.scene, self.state, self.arm.seq, self.joints.generation, self._down_at)
        if self._flex_cache is None or self._flex_cache[0] != key:
            flex, stalled = self.joints.flex_at(t, self._finger_forces, self._static_key(t))
            self._flex_cache = (key, flex, stalled)
        return self._flex_cache[1].copy(), self.joints.preshape_at(t)

    def _finger_forces(self, flex: Array, t: float) -> Array:
        """Summed contact force (N) of each finger with the fingers at ``flex``, at time t: the
        hand's stall check. The same contact as the pressure the sensors read and the head is
        judged by (_contact_at, the head's slide included), so the two cannot disagree."""
        if self.lettuce is None:
            return np.zeros(N_FINGERS)
        p = self._contact_at(t, np.asarray(flex, float), self.joints.preshape_at(t))[0]
        return np.asarray(p.sum(axis=1) * self.cfg.tactile.newton_per_count)

    def _pressure_of(self, k: Array, depth: Array) -> Array:
        # Leaves compact as they are squeezed: the body stiffens with depth (doubles at
        # compaction_depth), so a long close saturates the sensors and stalls the finger.
        d = np.clip(depth, 0.0, None)
        return np.asarray(k * d * (1.0 + d / self.cfg.tactile.compaction_depth))

    def true_pressure(self, t: float | None = None) -> tuple[Array, Array, Array]:
        """(true pressure (3,9) counts before noise/saturation, outward normals, local u)."""
        c = self._contact(self._t(t))
        return c[0], c[1], c[2]

    def _contact(self, t: float) -> tuple[Array, Array, Array, Array]:
        """:meth:`_contact_at` with the fingers where they are at ``t`` (cached per look)."""
        key = (t, self.scene, self.state, self.arm.seq, self.joints.generation, self._down_at)
        if self._contact_cache is not None and self._contact_cache[0] == key:
            return self._contact_cache[1]
        flex, pre = self._finger_state(t)
        out = self._contact_at(t, flex, pre)
        self._contact_cache = (key, out)
        return out

    def _contact_at(self, t: float, flex: Array, pre: float
                    ) -> tuple[Array, Array, Array, Array]:
        """Pressure, normals, local u of the 27 sensors with the fingers at ``flex`` and the
        slide (3,) of a head on the table: pushed by the first finger it slides along the
        closing axis (≤ max_slide) until the fingers' push balances the thumb's, as a real
        head does; a held head keeps the slide it had at lift-off."""
        # the stall search's last evaluation is the pressure of the same look: keep one
        lp0 = self._pose
        key = (t, self.scene, self.state, self.arm.seq, self._down_at, self._falling,
               None if lp0 is None else (lp0.x, lp0.y, lp0.yaw, lp0.z), flex.tobytes(), pre)
        if self._contact_at_memo is not None and self._contact_at_memo[0] == key:
            return self._contact_at_memo[1]
        zero = np.zeros((N_FINGERS, N_SENSORS))
        lt, lp = self.lettuce, self.lettuce_pose(t)
        if lt is None or lp is None:
            return zero, np.zeros((N_FINGERS, N_SENSORS, 3)), zero, np.zeros(3)
        pos, rot = self.arm.pose_at(t)
        pts = self.geometry.sensor_points(pos, rot, flex, pre)
        q = lp.to_local(pts)
        d, n_loc = lt.signed_depth_local(q)
        n = lp.dir_to_base(n_loc)
        u = q[..., 0]
        k = lt.stiffness_at(u)
        slide = np.zeros(3)
        smax = self.cfg.tactile.max_slide
        e3 = rot[:, 0].copy()
        e3[2] = 0.0
        ne = float(np.linalg.norm(e3))
        if self.state == "on_table" and smax > 0 and ne > 1e-6 and np.any(d > -smax):
            e3 /= ne
            delta = balance_slide(k.ravel(), d.ravel(), (n @ e3).ravel(), smax)
            d = d + delta * (n @ e3)
            slide = delta * e3  # the body moved by δ along e
        elif self._held_slide is not None and (
                self.state == "held" or self._falling):
            # the slide it had at lift-off, carried with the tool (see _judge_lift), until
            # the released head is down (it stays between the opening fingers till then)
            delta, axis = self._held_slide
            d = d + delta * (n @ (rot @ axis))
        out = (self._pressure_of(k, d), n, u, slide)
        self._contact_at_memo = (key, out)
        return out

    def _update(self, t: float) -> Array:
        p, _, _ = self.true_pressure(t)
        mx = float(p.max()) if p.size else 0.0
        if mx > self.peak_pressure:
            self.peak_pressure = mx
            self.peak = self._peak(p, t)
        lt, tc = self.lettuce, self.cfg.tactile
        if lt is not None and self._dose_t is not None and t > self._dose_t:
            # pressure held over time bruises too (physics.dose_rate), rectangle rule between
            # looks at the world (every 25 ms tactile sample while the hand node runs)
            self.dose += dose_rate(p, lt.damage_limit, tc.bruise_share) * (t - self._dose_t)
        if self._dose_t is None or t > self._dose_t:
            self._dose_t = t
        if lt is not None and not self.bruised and mx > lt.damage_limit:
            self.bruised = True
            self.events.append((t, "bruised", f"{mx:.0f} counts > limit "
                                              f"{lt.damage_limit:.0f}"))
        elif lt is not None and not self.bruised and self.dose > tc.bruise_dose:
            self.bruised = True
            self.events.append((t, "bruised", f"dose {self.dose:.1f} count·s > "
                                              f"{tc.bruise_dose:g} (held over "
                                              f"{tc.bruise_share:.0%} of {lt.damage_limit:.0f})"))
        self._carry_slip(t)
        self._fall_if_free(t, p)
        return p

    def _peak(self, p: Array, t: float) -> Peak:
        k, i = (int(x) for x in np.unravel_index(int(np.argmax(p)), p.shape))
        return Peak(float(p[k, i]), float(t), k, i, self.state, bool(self.joints.closing(t)))

    def _fall_if_free(self, t: float, p: Array) -> None:
        """A released head falls to the table once the opening fingers have let go of it (no
        sensor above contact) and none is in its way down (no sensor or fingertip inside it
        where it will lie): until then fingertips curled under its bulge still carry it.
        Checked at every look at the world (each 25 ms tactile sample while the hand node
        runs), so it falls at most a sample late."""
        if not self._falling or self.lettuce is None or self._pose is None:
            return
        tc = self.cfg.tactile
        if float(p.max()) > tc.contact_threshold:
            return
        pos, rot = self.arm.pose_at(t)
        flex, pre = self._finger_state(t)
        geo = self.geometry
        pts = np.concatenate([geo.sensor_points(pos, rot, flex, pre).reshape(-1, 3),
                              geo.tips(pos, rot, flex, pre)])
        lp = self._pose
        q = LettucePose(lp.x, lp.y, lp.yaw, 0.0).to_local(pts)
        depth, _ = self.lettuce.penetration_local(q)
        if float(self._pressure_of(self.lettuce.stiffness_at(q[..., 0]), depth).max()) \
                > tc.contact_threshold:
            return
        self._falling = False
        self._down_at = t

    def _carry_slip(self, t: float) -> None:
        """A carried head slips out once the relaxed grip no longer carries its weight
        (physics.relaxed_capacity): it falls where it is."""
        g, tc = self.last_grip, self.cfg.tactile
        if self.state != "held" or g is None or self._lifted_at is None:
            return
        cap = relaxed_capacity(g.capacity, t - self._lifted_at, tc.relax_share, tc.relax_time)
        if cap >= g.required / tc.hold_margin:
            return
        lp = self.lettuce_pose(t)
        assert lp is not None
        # it slides out of the closed fingers and is down at once (the wait in _fall_if_free
        # is for a hand that opens around it: a head left in the air under moving fingers
        # read 110 counts)
        self._pose = LettucePose(lp.x, lp.y, lp.yaw, lp.z)
        self._down_at = t
        self._attach = None
        self.state = "dropped"
        self.slipped = True
        self.events.append((t, "slipped", f"in the carry: relaxed capacity {cap:.1f} N < "
                                          f"{g.required / tc.hold_margin:.1f} N"))

    def grip(self, t: float | None = None) -> GripEval:
        """Would the head come up with the gripper if it were lifted now?"""
        t = self._t(t)
        self._settle_hand(t)
        tc = self.cfg.tactile
        p, n, u = self.true_pressure(t)
        lt, lp = self.lettuce, self.lettuce_pose(t)
        if lt is None or lp is None:
            return GripEval(0.0, 0.0, (0.0, 0.0), 0.0, 0.0, False)
        pos, rot = self.arm.pose_at(t)
        d2 = rot[:, 0]
        force = p * tc.newton_per_count
        sq = force * np.abs(n @ d2)
        thumb, fingers = float(sq[2].sum()), float(sq[:2].sum())
        share = lt.root_share(u)
        mu_s = (tc.friction_leaf + (tc.friction_root - tc.friction_leaf) * share) \
            * lt.friction_scale
        # Friction cone: a contact whose outward normal rises α above the horizontal can lift
        # at most N·(μ·cos α − sin α) — fingers pressing on the top slopes (α > atan μ) only
        # push down, those under the bulge (α < 0) cradle. Each side lifts with its own
        # contacts; the weaker side decides (the squeeze between them is equal and opposite).
        # Compliance: a finger sunk into the leaves sits in a pocket whose wall faces its
        # motion, so the effective normal turns toward that motion with depth (embed_depth).
        flex, pre = self._finger_state(t)
        # direction the finger's pads move as it flexes: down-and-in while it still leans out,
        # level when it points straight down, up-and-in once curled past vertical
        lean = self.geometry.splay - flex
        push = (np.sin(lean)[:, None] * rot[:, 2][None, :]
                + np.cos(lean)[:, None] * self.geometry.closing_dirs(rot, pre))
        kk = np.maximum(lt.stiffness_at(u), 1e-9)
        cd = tc.compaction_depth
        # invert p = k·d·(1 + d/cd) for the depth d
        depth = 0.5 * cd * (np.sqrt(1.0 + 4.0 * p / (kk * cd)) - 1.0)
        n_eff = n - (depth / tc.embed_depth)[..., None] * push[:, None, :]
        n_eff /= np.maximum(np.linalg.norm(n_eff, axis=-1, keepdims=True), 1e-12)
        nz = np.clip(n_eff[..., 2], -1.0, 1.0)
        lift = force * np.clip(mu_s * np.sqrt(1.0 - nz**2) - nz, 0.0, None)
        side_a, side_b = float(lift[2].sum()), float(lift[:2].sum())
        capacity = 2.0 * min(side_a, side_b)
        mu = float((mu_s * force).sum() / max(float(force.sum()), 1e-9))
        tcp = lp.to_local(pos[None, :])[0]
        lever = float(np.hypot(tcp[0] - lt.com_u, tcp[1]))
        # Contacts spread along the head (fingers 1 and 2 preshaped apart) resist the tilt.
        wsum = max(float(force.sum()), 1e-9)
        u_mean = float((force * u).sum() / wsum)
        spread = float(np.sqrt((force * (u - u_mean) ** 2).sum() / wsum))
        required = lt.mass * G * tc.hold_margin * (1.0 + lever / (tc.torque_lever + 2 * spread))
        return GripEval(capacity, required, (thumb, fingers), mu, lever, capacity >= required)

    # ------------------------------------------------------------------ arm

    def move(self, position: Array, rotation: Array, speed: float,
             t: float | None = None) -> Motion:
        """Command a straight-line move at ``t``; returns when it arrives or faults."""
        t = self._t(t)
        self._settle_hand(t)
        self._update(t)
        position = np.asarray(position, float)
        p_now, _ = self.arm.pose_at(t)
        if (self.state == "on_table" and not self.arm.fault
                and position[2] > p_now[2] + 5.0):
            p, _, _ = self.true_pressure(t)
            if np.any(p > self.cfg.tactile.contact_threshold):
                self._judge_lift(t)
        # freeze the fingers' motion history at the command (their geometry changes now)
        self.joints.rebase(t, self._finger_forces, self._static_key(t))
        flex, pre = self._finger_state(t)
        geo = self.geometry

        give = self.cfg.tactile.tip_give

        def lowest(pos: Array, rot: Array) -> float:
            # compliant fingertips give tip_give mm against the table before the arm stops
            return float(min(pos[2], geo.tips(pos, rot, flex, pre)[:, 2].min() + give))

        force_stop = ""
        if self.faults.stop_next_move:
            self.faults.stop_next_move = False
            force_stop = "injected: protective stop"
        motion = self.arm.command(t, position, np.asarray(rotation, float), speed, lowest,
                                  force_stop)
        if motion.fault and not motion.fault.startswith("arm is in a protective stop"):
            self.events.append((motion.arrival, "protective_stop", motion.fault))
        return motion

    def _judge_lift(self, t: float) -> None:
        g = self.grip(t)
        self.last_grip = g
        lp0 = self.lettuce_pose(t)
        assert lp0 is not None
        slide = self._contact(t)[3]
        lp = LettucePose(lp0.x + float(slide[0]), lp0.y + float(slide[1]), lp0.yaw, lp0.z)
        self._pose = lp
        if g.holds:
            pos, rot = self.arm.pose_at(t)
            # Attached where it lay, its slide carried along as the same linear depth offset
            # _contact applied on the table: moving the body rigidly by the slide instead
            # changed the contact depths the linearised slide had (a 14 mm slide read 57
            # counts before lift-off and 93 after, in the supervisor: a bruise made by the
            # arithmetic, not by the grip).
            centre = np.array([lp0.x, lp0.y, lp0.z])
            self._attach = (rot.T @ (centre - pos), lp0.yaw - self._tool_yaw(rot))
            e3 = rot[:, 0].copy()
            e3[2] = 0.0
            ne = float(np.linalg.norm(e3))
            if ne > 1e-6:
                e3 /= ne
                self._held_slide = (float(slide @ e3), rot.T @ e3)
            self.state = "held"
            self._lifted_at = t
            self.events.append((t, "lifted", f"capacity {g.capacity:.1f} N >= "
                                             f"{g.required:.1f} N"))
        else:
            rng = np.random.default_rng([self._key, self.scene, 7])
            self._pose = LettucePose(lp.x + float(rng.normal(0, 4)), lp.y + float(rng.normal(0, 4)),
                                     lp.yaw + float(rng.normal(0, 0.05)), 0.0)
            self.slipped = True
            self.events.append((t, "slipped", f"capacity {g.capacity:.1f} N < "
                                              f"{g.required:.1f} N"))

    def halt(self, t: float | None = None) -> None:
        t = self._t(t)
        self._settle_hand(t)
        self._update(t)
        self.arm.halt(t)

    def reset_arm(self, t: float | None = None) -> None:
        self.arm.reset(self._t(t))

    def arm_state(self, t: float | None = None) -> ArmState:
        t = self._t(t)
        self._settle_hand(t)
        pos, rot = self.arm.pose_at(t)
        return ArmState(stamp=t, position=pos.copy(), rotation=rot.copy(),
                        moving=self.arm.moving(t) and not self.arm.fault_at(t),
                        fault=("protective_stop: " + self.arm.fault_at(t)
                               if self.arm.fault_at(t) else ""),
                        seq=self.arm.seq)

    # ------------------------------------------------------------------ hand

    def _release_if_opening(self, t: float, opening: bool) -> None:
        if self.state != "held" or not opening:
            return
        lp = self.lettuce_pose(t)
        assert lp is not None
        self._pose = LettucePose(lp.x, lp.y, lp.yaw, lp.z)  # down once the fingers let go
        self._down_at = None
        self._falling = True
        self._attach = None
        px, py, _ = self.cfg.place_point
        if np.hypot(lp.x - px, lp.y - py) <= self.cfg.place_radius:
            self.state = "placed"
        else:
            self.state = "dropped"
        self.events.append((t, self.state, f"released at ({lp.x:.0f}, {lp.y:.0f}) mm"))

    def hand_velocity(self, v: Array, t: float | None = None, lag: float = 0.0) -> None:
        v = np.asarray(v, float).copy()

        def apply(t: float) -> None:
            self._release_if_opening(t, bool(np.any(v < 0)))
            self.joints.set_velocity(t, v, self._finger_forces, self._static_key(t))
        self.hand_command(self._t(t), lag, apply)

    def hand_position(self, flex: Array, preshape: float, t: float | None = None,
                      speed: float | None = None, lag: float = 0.0) -> None:
        flex = np.asarray(flex, float).copy()

        def apply(t: float) -> None:
            cur, _ = self._finger_state(t)
            self._release_if_opening(t, bool(np.any(flex < cur - 0.05)))
            self.joints.set_position(t, flex, preshape, self._finger_forces, speed,
                                     self._static_key(t))
        self.hand_command(self._t(t), lag, apply)

    def hand_stop(self, t: float | None = None, lag: float = 0.0) -> None:
        def apply(t: float) -> None:
            self.joints.stop(t, self._finger_forces, self._static_key(t))
        self.hand_command(self._t(t), lag, apply)

    def hand_command(self, t: float, lag: float, apply: Callable[[float], None]) -> None:
        """A hand command sent at ``t`` that the hand obeys ``lag`` s later, after every
        command sent before it (a real hand node applies them in turn: its 30 Hz loop and
        ``/set_speed`` stall make them land 40–130 ms late). Lag 0 with nothing pending
        applies it at once, as before."""
        self._settle_hand(t)
        land = t + max(0.0, float(lag))
        if self._hand_pending:  # never before a command sent earlier
            land = max(land, self._hand_pending[-1][0])
        self._hand_pending.append((land, apply))
        self._settle_hand(t)

    def _settle_hand(self, t: float) -> None:
        """Apply every pending hand command that has landed by ``t``, at its landing time.
        Called before the world is looked at (samples, moves, frames, truth), so nothing sees
        a time after a command landed without its effect."""
        if self._hand_applying:
            return
        self._hand_applying = True
        try:
            pending = self._hand_pending
            while pending and pending[0][0] <= t:
                land, apply = pending.pop(0)
                self._update(land)
                apply(land)
        finally:
            self._hand_applying = False

    def hand_sample(self, t: float, seq: int) -> TactileSample:
        """The hand_state sample at ``t`` (noise keyed by ``seq`` for reproducibility)."""
        self._settle_hand(t)
        tc = self.cfg.tactile
        p = self._update(t)
        rng = np.random.default_rng([self._key, 1, int(seq)])
        raw = self._offsets + rng.normal(0.0, tc.noise_sigma, p.shape) + p
        raw = np.clip(np.rint(raw), -tc.saturation - 1, tc.saturation)
        contact = p > tc.contact_threshold
        f = self.faults
        if f.stuck_sensor is not None:
            k, i, val = f.stuck_sensor
            raw[k, i] = val
        if f.saturated_sensor is not None:
            k, i = f.saturated_sensor
            raw[k, i] = tc.saturation
            contact[k, i] = True
        if self.lettuce is not None and (self.reading_peak is None
                                         or float(raw.max()) > self.reading_peak.value):
            self.reading_peak = self._peak(raw, t)
        flex, _ = self._finger_state(t)
        assert self._flex_cache is not None
        stalled = self._flex_cache[2]
        closing = self.joints.closing(t) and not bool(np.all(stalled))
        return TactileSample(stamp=float(t), seq=int(seq), pressure=raw.astype(np.float32),
                             contact=contact, flex=flex.astype(np.float32),
                             preshape=float(self.joints.preshape_at(t)), closing=closing)

    # ------------------------------------------------------------------ camera

    def _view(self, t: float, with_scene: bool = True) -> SceneView:
        items: list[tuple[Lettuce, LettucePose]] = []
        lp = self.lettuce_pose(t) if with_scene else None
        if lp is not None and self.lettuce is not None:
            if self.state == "on_table":
                sl = self._contact(t)[3]
                lp = LettucePose(lp.x + float(sl[0]), lp.y + float(sl[1]), lp.yaw, lp.z)
            items.append((self.lettuce, lp))
        gripper = None
        if with_scene:
            pos, rot = self.arm.pose_at(t)
            x0, x1, y0, y1 = self.cfg.table_area
            if x0 <= pos[0] <= x1 and y0 <= pos[1] <= y1:
                gripper = (pos, rot)
        return SceneView(items, gripper)

    def ideal_depth(self, t: float | None = None) -> Array:
        """Noise-free depth (float mm) of the scene at ``t`` (for tests and features work)."""
        return self.renderer.ideal_depth(self._view(self._t(t)))

    def capture(self, t: float | None = None, color: bool = True) -> DepthFrame:
        """A fresh noisy depth frame (+ colour JPEG) of the scene at ``t``."""
        return self.capture_job(t, color)()

    def capture_job(self, t: float | None = None, color: bool = True
                    ) -> Callable[[], DepthFrame]:
        """:meth:`capture` in two steps: the scene at ``t`` is fixed now (world state, frame
        number, noise seed); the returned call renders it and touches no world state, so it
        may run in a worker thread while the hand's 40 Hz loop keeps the event loop (the
        render, noise and JPEG take ~20 ms of wall time: 200 ms of sim time at rate 10)."""
        t = self._t(t)
        self._settle_hand(t)
        self._update(t)
        self._frame_seq += 1
        seq = self._frame_seq
        view = self._view(t)
        rng = np.random.default_rng([self._key, 2, seq])
        renderer = self.renderer
        w, h = self.cfg.color_size if color else (0, 0)

        def render() -> DepthFrame:
            depth = renderer.depth(view, rng)
            jpeg = renderer.color_jpeg(view) if color else np.zeros(0, np.uint8)
            return DepthFrame(stamp=t, seq=seq, depth=depth, color_jpeg=jpeg,
                              color_width=w, color_height=h)
        return render

    def reference(self) -> DepthFrame:
        """The empty table, rendered once with its own noise (as captured at commissioning)."""
        if self._reference is None:
            view = self._view(0.0, with_scene=False)
            rng = np.random.default_rng([self._key, 3])
            depth = self.renderer.depth(view, rng)
            jpeg = self.renderer.color_jpeg(view)
            w, h = self.cfg.color_size
            self._reference = DepthFrame(stamp=self.clock.now(), seq=0, depth=depth,
                                         color_jpeg=jpeg, color_width=w, color_height=h,
                                         reference=True)
        return self._reference

    # ------------------------------------------------------------------ truth

    @property
    def truth(self) -> Truth:
        return self.truth_at(None)

    def truth_at(self, t: float | None) -> Truth:
        t = self._t(t)
        self._settle_hand(t)
        if self.lettuce is not None:
            self._update(t)  # first: it may let a released head fall (_fall_if_free)
        lt, lp = self.lettuce, self.lettuce_pose(t)
        if lt is None or lp is None:
            raise ConfigError("no scene: call World.new_scene() first", field="scene")
        return Truth(scene=self.scene, batch=self.batch_name, lettuce_index=lt.index,
                     centre=np.array([lp.x, lp.y, lp.z]), theta=float(lp.yaw),
                     length=lt.length, width=lt.width, height=lt.height,
                     root_stiffness=lt.root_stiffness, leaf_stiffness=lt.leaf_stiffness,
                     mass=lt.mass, weight=lt.mass * G, damage_limit=lt.damage_limit,
                     com=lp.point_to_base(lt.com_u), state=self.state, bruised=self.bruised,
                     slipped=self.slipped, peak_pressure=self.peak_pressure,
                     events=list(self.events), lettuce=lt, started=self.scene_started,
                     peak=self.peak, reading_peak=self.reading_peak)
