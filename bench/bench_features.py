"""Feature extraction speed per 512×424 frame, against a baseline measured in the same run.

Run: ``.venv/bin/python bench/bench_features.py [--scenes 30 --rounds 15]``.

- ``extract_state``: policies.features (cv2 threshold/open/label on the bounding box of what
  stands out, outline on the table plane, window medians at a, b, c).
- baseline: the straightforward version written here — scipy.ndimage opening + label, the
  largest label by bincount, every mask pixel back-projected with numpy, pixel moments for the
  centroid and axes, nanmedian windows for heights and mask pixels in a band for widths.

Also printed: where extract_state's time goes (height image, segmentation, the rest) and the
accuracy of both against the scenes' ground truth (the baseline measures the visible surface,
so it is biased toward the camera where perspective is strong).

``--independent N`` also renders N steep-rimmed and N gently sloped bodies with the tests' second
ray-caster (``tests/policies/raycast.py``: its own body model, Kinect v2 camera and sensor model,
nothing shared with the scenes above or the sim) and prints the state's errors against its
closed-form truth: length and width (the footprint's extents), the centroid (the footprint's
area centroid; also its distance from the middle of the extents), θ and the root-end direction.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from policies.camera import CameraModel
from policies.features import FeatureConfig, extract_state
from policies.features.blobs import segment
from policies.features.height import default_camera, height_and_invalid
from tests.policies.scenes import Scene, make_scene, random_body


def baseline_state(depth: np.ndarray, reference: np.ndarray, cam: CameraModel,
                   cfg: FeatureConfig) -> np.ndarray:
    """Straightforward numpy/scipy state: the same 12 numbers, no attention to speed."""
    d = depth.astype(np.float64)
    r = reference.astype(np.float64)
    d[d <= 0] = np.nan
    r[r <= 0] = np.nan
    h = r - d
    mask = np.nan_to_num(h, nan=0.0) > cfg.min_height_mm
    mask = ndimage.binary_opening(mask, structure=np.ones((3, 3)))
    lab, n = ndimage.label(mask, structure=np.ones((3, 3)))
    if n == 0:
        raise RuntimeError("no object")
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    obj = lab == int(np.argmax(sizes))
    v, u = np.nonzero(obj & np.isfinite(h))
    pts = cam.pixel_to_base(u.astype(float), v.astype(float), d[v, u])
    xy = pts[:, :2]
    a = xy.mean(axis=0)
    cov = np.cov((xy - a).T, bias=True)
    ev, evec = np.linalg.eigh(cov)
    length, width = 4 * math.sqrt(ev[1]), 4 * math.sqrt(ev[0])
    ax = evec[:, 1]
    s = (xy - a) @ ax
    hv = h[v, u]
    if hv[s < 0].mean() > hv[s > 0].mean():
        ax, s = -ax, -s
    tcoord = (xy - a) @ np.array([-ax[1], ax[0]])

    def height_at(p: np.ndarray) -> float:
        k = int(np.argmin(np.sum((xy - p) ** 2, axis=1)))
        uu, vv = u[k], v[k]
        half = cfg.window_px // 2
        return float(np.nanmedian(h[vv - half:vv + half + 1, uu - half:uu + half + 1]))

    def width_at(s0: float) -> float:
        band = np.abs(s - s0) < 5.0
        return float(tcoord[band].max() - tcoord[band].min()) if np.any(band) else math.nan

    b, c = a + 0.25 * length * ax, a - 0.25 * length * ax
    h_a = height_at(a)
    return np.array([a[0], a[1], h_a, h_a, length, width, ax[0], ax[1], height_at(b),
                     width_at(0.25 * length), height_at(c), width_at(-0.25 * length)])


CPU: dict[int, list[float]] = {}  # id(wall list) → CPU seconds of the same calls


def timed(fn: Callable[[Scene], object], scenes: list[Scene], rounds: int) -> list[float]:
    """Wall seconds per call; the process CPU seconds of the same calls go to ``CPU`` (on a
    shared machine a frame's CPU time moves less with the other processes than its wall time
    does)."""
    for sc in scenes[:3]:
        fn(sc)
    out, cpu = [], []
    for _ in range(rounds):
        for sc in scenes:
            t0, c0 = time.perf_counter(), time.process_time()
            fn(sc)
            out.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    CPU[id(out)] = cpu
    return out


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q))


def accuracy(states: list[np.ndarray], scenes: list[Scene]) -> tuple[float, float, float]:
    cen, ang, rel = [], [], []
    for s, sc in zip(states, scenes, strict=True):
        t = sc.truths[0]
        cen.append(math.hypot(s[0] - t.x, s[1] - t.y))
        th = math.atan2(s[7], s[6])
        ang.append(abs(math.degrees((th - t.theta + math.pi) % (2 * math.pi) - math.pi)))
        rel.append(max(abs(s[4] / t.length - 1), abs(s[5] / t.width - 1)))
    return max(cen), max(ang), 100 * max(rel)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--independent", type=int, default=0, metavar="N",
                    help="also N steep + N gentle bodies from the independent ray-caster")
    args = ap.parse_args()

    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    scenes = [make_scene([random_body(rng)], rng) for _ in range(args.scenes)]
    print(f"{len(scenes)} scenes rendered in {time.perf_counter() - t0:.1f} s "
          f"(lettuce-like bodies anywhere in the pick area, Kinect noise and holes)")
    cam, cfg = default_camera(), FeatureConfig()

    ours = timed(lambda sc: extract_state(sc.depth, sc.reference), scenes, args.rounds)
    base_rounds = max(2, args.rounds // 5)
    base = timed(lambda sc: baseline_state(sc.depth, sc.reference, cam, cfg), scenes,
                 base_rounds)
    t_h = timed(lambda sc: height_and_invalid(sc.depth, sc.reference, cam), scenes, args.rounds)
    hs = [height_and_invalid(sc.depth, sc.reference, cam)[0] for sc in scenes]
    t_s = []
    for _ in range(args.rounds):
        for h in hs:
            t1 = time.perf_counter()
            segment(h, cfg)
            t_s.append(time.perf_counter() - t1)

    acc_ours = accuracy([extract_state(sc.depth, sc.reference).state for sc in scenes], scenes)
    acc_base = accuracy([baseline_state(sc.depth, sc.reference, cam, cfg) for sc in scenes],
                        scenes)
    p50_o, p50_b = pct(ours, 50), pct(base, 50)
    print()
    c50_o, c50_b = pct(CPU[id(ours)], 50), pct(CPU[id(base)], 50)
    print(f"{'per frame':<26} {'p50 ms':>8} {'p95 ms':>8} {'ratio':>7}   {'cpu p50':>7} "
          f"{'ratio':>7}   {'max |Δa| mm':>11} {'max Δθ °':>9} {'max l,w %':>9}")
    print(f"{'baseline (scipy + numpy)':<26} {p50_b:8.2f} {pct(base, 95):8.2f} {1.0:7.2f}   "
          f"{c50_b:7.2f} {1.0:7.2f}   {acc_base[0]:11.2f} {acc_base[1]:9.2f} "
          f"{acc_base[2]:9.2f}")
    print(f"{'extract_state':<26} {p50_o:8.2f} {pct(ours, 95):8.2f} {p50_b / p50_o:7.2f}x  "
          f"{c50_o:7.2f} {c50_b / c50_o:7.2f}x  {acc_ours[0]:11.2f} {acc_ours[1]:9.2f} "
          f"{acc_ours[2]:9.2f}")
    print()
    rest = p50_o - pct(t_h, 50) - pct(t_s, 50)
    print("where extract_state's p50 goes:")
    print(f"  height image (subtract, invalid → NaN)  {pct(t_h, 50):6.2f} ms")
    print(f"  threshold + open + label                {pct(t_s, 50):6.2f} ms")
    print(f"  outline, moments, a/b/c look-ups, rest  {rest:6.2f} ms")
    print(f"target ≤ 3 ms p50: {'met' if p50_o <= 3.0 else 'NOT met'} "
          f"(samples: ours {len(ours)}, baseline {len(base)}; "
          f"machine load {Path('/proc/loadavg').read_text().split()[0]})")
    if args.independent:
        independent(args.independent, args.seed)


def independent(n: int, seed: int) -> None:
    from tests.policies.raycast import Camera, Kinect, random_mound, render

    cam = Camera()
    model = CameraModel(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy,
                        base_from_camera=cam.base_from_camera())
    cfg = FeatureConfig()
    print()
    print(f"independent ray-caster, {n} bodies per rim (errors: max / median; centroid mm, θ °)")
    print(f"{'rim':<7} {'who':<9} {'length %':>13} {'width %':>13} {'centroid':>11} "
          f"{'Δ centre':>11} {'θ':>11} {'root end':>9}")
    for k, rim in enumerate(("steep", "gentle")):
        rng = np.random.default_rng(1000 * (seed + 1) + k)
        frames = []
        for _ in range(n):
            body = random_mound(rng, rim, cam)
            frames.append(render([body], rng, cam, Kinect()))
        for who in ("ours", "baseline"):
            rows = []
            for fr in frames:
                t = fr.truths[0]
                if who == "ours":
                    f = extract_state(fr.depth, fr.reference, model)
                    st, amb = f.state, f.ambiguous_direction
                else:
                    st, amb = baseline_state(fr.depth, fr.reference, model, cfg), False
                th = math.atan2(st[7], st[6])
                dth = abs(math.degrees((th - t.theta + math.pi) % (2 * math.pi) - math.pi))
                rows.append((100 * abs(st[4] / t.length - 1), 100 * abs(st[5] / t.width - 1),
                             math.hypot(st[0] - t.x, st[1] - t.y),
                             math.hypot(st[0] - t.centre_x, st[1] - t.centre_y),
                             min(dth, 180 - dth), (dth < 90) and not amb))
            a = np.asarray(rows, dtype=float)

            def mm(j: int, a: np.ndarray = a) -> str:
                return f"{a[:, j].max():5.1f} / {np.median(a[:, j]):4.1f}"

            print(f"{rim:<7} {who:<9} {mm(0):>13} {mm(1):>13} {mm(2):>11} {mm(3):>11} "
                  f"{mm(4):>11} {int(a[:, 5].sum()):>4}/{len(a)}")


if __name__ == "__main__":
    main()
