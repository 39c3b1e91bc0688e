"""Vision costs: render a colour+depth pair, detect the anchor, and a naive full-frame pipeline as the baseline.

    /work/venv/bin/python bench/bench_vision.py [--frames 500] [--threads 1]

Prints median and p99 (ms) of: rendering one pair (noise on, as the mock does), ``AnchorDetector.detect`` on each
frame searched around the previous frame's box (as the daemon does with one anchor in view: target median
<= 0.4 ms), the same frame searched whole (today's fallback, and the detector before the window: target <= 1 ms),
and the naive pipeline on the same frame: the same detector with ``search_downsample = 1`` (HSV threshold and
opening over the whole full-resolution frame, then the same measurement); the ratios to the whole-frame search, and
how often the window's detections differed from the whole frame's (they must not).
OpenCV runs on ``--threads`` threads (1: the "one core" of the target).

``--baseline DIR`` (a checkout holding ``hal/sim/render.py`` and ``driftd/perception/anchor.py``, e.g. ``git worktree
add DIR <commit>``) instead compares this tree's renderer and detector with that checkout's, in one process: both
modules are loaded side by side (their imports come from this tree), run alternately on the same poses and frames
(``--frames``, at most 100: both trees' frames are kept), ``--reps`` times, and the **minimum** per-frame time of
each is printed with the ratio, and whether the frames and detections are identical. On a shared machine this is
the figure to trust: the medians above move with the load by 2x, a minimum of alternating runs by a few per cent.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import pathlib
import sys
import time
from types import ModuleType

import cv2
import numpy as np

from driftd.perception.anchor import AnchorDetector, DetectorParams, search_window
from hal.samples import RgbdFrame
from hal.sim.render import BarrelRenderer, Cylinder, RenderParams


def stats(ts: list[float]) -> tuple[float, float]:
    a = np.asarray(ts) * 1e3
    return float(np.median(a)), float(np.percentile(a, 99))


def drift_poses(n: int) -> list[tuple[float, float, float]]:
    """The paper's drift: the camera ~1 m from the anchor, looking a little to its right, swinging with the car."""
    poses = []
    for i in range(n):
        a = 2 * math.pi * i / 150
        r = 1.0 + 0.15 * math.sin(3.1 * a)
        x, y = r * math.cos(a), r * math.sin(a)
        psi = math.atan2(-y, -x) + 0.17 + 0.1 * math.sin(1.7 * a)
        poses.append((x - 0.15 * math.cos(psi), y - 0.15 * math.sin(psi), psi))
    return poses


def _load(name: str, path: pathlib.Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"bench_vision: cannot load {path}: is --baseline a checkout of this project?")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up while the class is built
    spec.loader.exec_module(mod)
    return mod


def compare(baseline: pathlib.Path, n_frames: int, reps: int) -> None:
    """This tree's renderer and detector against ``baseline``'s, alternating in this process (module docstring)."""
    here = pathlib.Path(__file__).resolve().parents[1]
    poses = drift_poses(n_frames)
    trees = {}
    for name, root in (("this tree", here), ("baseline", baseline)):
        render = _load(f"_render_{len(trees)}", root / "hal/sim/render.py")
        anchor = _load(f"_anchor_{len(trees)}", root / "driftd/perception/anchor.py")
        renderer = render.BarrelRenderer(params=render.RenderParams(
            image_noise_sigma=3.0, depth_subpixel_px=0.08, depth_hole_prob=0.01), rng=np.random.default_rng(1))
        anchors = [render.Cylinder(0.0, 0.0)]
        det = anchor.AnchorDetector()
        frames = [RgbdFrame(0, 0, i, *renderer.render_car(*p, anchors)) for i, p in enumerate(poses)]
        first = [det.detect(f) for f in frames]
        nears = [anchor.search_window(d[0], det.params.track_margin_px) if len(d) == 1 else None for d in first]
        trees[name] = (renderer, anchors, det, frames, nears, first)
    a, b = trees["this tree"], trees["baseline"]
    same_frames = all(np.array_equal(fa.color_bgr, fb.color_bgr) and np.array_equal(fa.depth_z16, fb.depth_z16)
                      for fa, fb in zip(a[3], b[3], strict=True))
    same_dets = repr(a[5]) == repr(b[5]) and repr([a[2].detect(f, n) for f, n in zip(a[3], a[4], strict=True)]) == \
        repr([b[2].detect(f, n) for f, n in zip(b[3], b[4], strict=True)])
    best: dict[tuple[str, str], float] = {}
    for _ in range(reps):
        for name, tree in trees.items():
            for what, dt in _time_once(tree, poses).items():
                best[(what, name)] = min(best.get((what, name), math.inf), dt)
    print(f"{n_frames} frames x {reps} alternating reps, minimum per frame (one process, OpenCV threads "
          f"{cv2.getNumThreads()}); frames identical: {same_frames}, detections identical: {same_dets}")
    for what in ("render colour+depth pair", "detect, previous box first", "detect, whole frame"):
        t, bl = best[(what, "this tree")], best[(what, "baseline")]
        print(f"  {what:27s} this tree {1e3 * t:.3f} ms   baseline {1e3 * bl:.3f} ms   ratio {bl / t:.2f}x")


def _time_once(tree: tuple, poses: list[tuple[float, float, float]]) -> dict[str, float]:
    """Seconds per frame of each job, once over ``poses`` (the tree's renderer, and its detector on its frames)."""
    renderer, anchors, det, frames, nears, _ = tree
    out = {}
    t0 = time.perf_counter()
    for p in poses:
        renderer.render_car(*p, anchors)
    t1 = time.perf_counter()
    for f, n in zip(frames, nears, strict=True):
        det.detect(f, n)
    t2 = time.perf_counter()
    for f in frames:
        det.detect(f)
    t3 = time.perf_counter()
    out["render colour+depth pair"] = (t1 - t0) / len(poses)
    out["detect, previous box first"] = (t2 - t1) / len(poses)
    out["detect, whole frame"] = (t3 - t2) / len(poses)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--baseline", help="another checkout: compare its renderer and detector with this tree's")
    ap.add_argument("--reps", type=int, default=15, help="with --baseline: alternating repetitions")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    if args.baseline:
        compare(pathlib.Path(args.baseline).resolve(), min(args.frames, 100), args.reps)
        return
    renderer = BarrelRenderer(params=RenderParams(image_noise_sigma=3.0, depth_subpixel_px=0.08,
                                                  depth_hole_prob=0.01), rng=np.random.default_rng(1))
    anchors = [Cylinder(0.0, 0.0)]
    det = AnchorDetector()
    baseline = AnchorDetector(DetectorParams(search_downsample=1))
    poses = drift_poses(args.frames)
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
