"""Vision costs: render a colour+depth pair, detect the anchor, and a naive full-frame pipeline as the baseline.

    /work/venv/bin/python bench/bench_vision.py [--frames 500] [--threads 1]

Prints median and p99 (ms) of: rendering one pair (noise on, as the mock does), ``AnchorDetector.detect`` on each
frame searched around the previous frame's box (as the daemon does with one anchor in view: target median
<= 0.4 ms), the same frame searched whole (today's fallback, and the detector before the window: target <= 1 ms),
and the naive pipeline on the same frame: the same detector with ``search_downsample = 1`` (HSV threshold and
opening over the whole full-resolution frame, then the same measurement); the ratios to the whole-frame search, and
how often the window's detections differed from the whole frame's (they must not).
OpenCV runs on ``--threads`` threads (1: the "one core" of the target).
"""

from __future__ import annotations

import argparse
import math
import time

import cv2
import numpy as np

from driftd.perception.anchor import AnchorDetector, DetectorParams, search_window
from hal.samples import RgbdFrame
from hal.sim.render import BarrelRenderer, Cylinder, RenderParams


def stats(ts: list[float]) -> tuple[float, float]:
    a = np.asarray(ts) * 1e3
    return float(np.median(a)), float(np.percentile(a, 99))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    renderer = BarrelRenderer(params=RenderParams(image_noise_sigma=3.0, depth_subpixel_px=0.08,
                                                  depth_hole_prob=0.01), rng=np.random.default_rng(1))
    anchors = [Cylinder(0.0, 0.0)]
    det = AnchorDetector()
    baseline = AnchorDetector(DetectorParams(search_downsample=1))
    # The paper's drift: the camera ~1 m from the anchor, looking a little to its right, swinging with the car.
    poses = []
    for i in range(args.frames):
        a = 2 * math.pi * i / 150
        r = 1.0 + 0.15 * math.sin(3.1 * a)
        x, y = r * math.cos(a), r * math.sin(a)
        psi = math.atan2(-y, -x) + 0.17 + 0.1 * math.sin(1.7 * a)
        poses.append((x - 0.15 * math.cos(psi), y - 0.15 * math.sin(psi), psi))
    # One frame at a time, as the simulation does (keeping 500 frames would time page faults, not rendering).
    render_ts, near_ts, det_ts, naive_ts, found, windowed, differ = [], [], [], [], 0, 0, 0
    renderer.render_car(*poses[0], anchors)  # the noise pools are built on the first call
    near = None
    for i, (x, y, psi) in enumerate(poses):
        t0 = time.perf_counter()
        color, depth = renderer.render_car(x, y, psi, anchors)
        t1 = time.perf_counter()
        frame = RgbdFrame(0, 0, i, color, depth)
        tracked = det.detect(frame, near)
        t2 = time.perf_counter()
        whole = det.detect(frame)
        t3 = time.perf_counter()
        baseline.detect(frame)
        t4 = time.perf_counter()
        found += bool(whole)
        differ += tracked != whole
        if near is not None:
            windowed += 1
            near_ts.append(t2 - t1)
        near = search_window(tracked[0], det.params.track_margin_px) if len(tracked) == 1 else None
        render_ts.append(t1 - t0)
        det_ts.append(t3 - t2)
        naive_ts.append(t4 - t3)
    r_med, r_p99 = stats(render_ts)
    w_med, w_p99 = stats(near_ts)
    d_med, d_p99 = stats(det_ts)
    n_med, n_p99 = stats(naive_ts)
    print(f"frames {len(poses)} (640x480), opencv threads {cv2.getNumThreads()}, anchor found in {found}, "
          f"searched from the previous box in {windowed}, detections differing from the whole frame's: {differ}")
    print(f"render colour+depth pair   median {r_med:.3f} ms   p99 {r_p99:.3f} ms   (target <= 1 ms)")
    print(f"detect, previous box first median {w_med:.3f} ms   p99 {w_p99:.3f} ms   (target median <= 0.4 ms)")
    print(f"detect, whole frame        median {d_med:.3f} ms   p99 {d_p99:.3f} ms   (target <= 1 ms)")
    print(f"naive full-frame baseline  median {n_med:.3f} ms   p99 {n_p99:.3f} ms   (full-frame HSV + opening)")
    print(f"naive / detect             median {n_med / d_med:.2f}x   (the whole-frame search)")
    print(f"whole / previous box first median {d_med / w_med:.2f}x")


if __name__ == "__main__":
    main()
