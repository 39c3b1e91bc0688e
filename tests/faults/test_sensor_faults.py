"""The sensor rows of the fault matrix: each source (ZED, D435i, gyro, AHRS heading) x each delivery fault.

Every run: the shipped sim config, seed 1, the car drifting from 0.2 s; the fault is active for ``DURATION_S``
from ``START_S`` (steady drift, the radius fit long full); ``RUN_S`` leaves 1.5 s to see the source come back.
Each row asserts its reaction (which counter moves, by how much, and when), that the drift held (no failsafe,
mode ``drift`` throughout, position error against truth within ``POS_ERR_MAX_M``), that no tick drove without a
fresh estimate, that no command carried a NaN, that the run ends safe and that every delivered sample is
accounted for (``daemon_kit.unaccounted``).
"""

from __future__ import annotations

import numpy as np
import pytest
from daemon_kit import DaemonRun, driven_without_fresh_estimate, nonfinite_commands, run_daemon, unaccounted
from fault_matrix import Row

START_S, DURATION_S, RUN_S = 3.0, 2.0, 6.5
END_S = START_S + DURATION_S
EXTRA_LATENCY_S = 0.1  # above the 80 ms fusion horizon minus each sensor's own latency: every delayed sample is late
POS_ERR_MAX_M = 0.1
HORIZON_S = 0.08  # the shipped [queue] horizon_s: the estimator sees a sample once it is this old
RATE_HZ = {"zed": 100, "d435i": 60, "gyro": 200, "heading": 100}
DEVICE = {"zed": "pose", "d435i": "rgbd", "gyro": "imu", "heading": "imu"}
LABEL = {"zed": "ZED pose", "d435i": "D435i", "gyro": "gyro", "heading": "AHRS heading"}
KIND_TEXT = {"dropout": "dropout", "burst": "burst (held, then all at once)", "reorder": "reordered (swapped pairs)",
             "extra_latency": f"+{EXTRA_LATENCY_S * 1000:.0f} ms latency", "nonfinite": "NaN values",
             "stuck": "stuck (last value repeated)"}
SOURCES = tuple(RATE_HZ)
KINDS = tuple(KIND_TEXT)


def _n(src: str) -> int:
    """Samples (D435i: frames, one anchor fix each) true inside the fault window."""
    return round(RATE_HZ[src] * DURATION_S)


def _run(src: str, kind: str) -> DaemonRun:
    fault = {"source": src, "kind": kind, "start_s": START_S, "duration_s": DURATION_S,
             "magnitude": EXTRA_LATENCY_S if kind == "extra_latency" else 0.0}
    return run_daemon(RUN_S, [fault], seed=1)


def _drift_held(r: DaemonRun) -> float:
    """Asserts the car kept drifting on a good estimate through the fault; returns the worst position error."""
    assert r.summary["faults"] == [], r.summary["faults"]
    assert r.daemon.cfg.component("queue").horizon_s == HORIZON_S
    assert r.modes_between(0.5, RUN_S) == {"drift"}
    errs = r.position_errors_m(START_S, END_S + 1.0)
    assert errs and max(errs) < POS_ERR_MAX_M
    return max(errs)


def _after(r: DaemonRun, src: str, outcome: str = "fused") -> float:
    """Seconds after the window's end until ``src`` was fused again (asserted to happen within 1 s)."""
    t = r.first_outcome(src, outcome, after_s=END_S)
    assert t is not None and t - END_S < 1.0, t
    return t - END_S


def _dropout(r: DaemonRun, src: str, err: float) -> tuple[str, str]:
    dropped = r.daemon.devices[DEVICE[src]].counters["dropped"]
    assert dropped == _n(src)
    assert r.outcomes(src, START_S + 0.2, END_S) == {}  # nothing of it after the last in-flight one
    back = _after(r, src)
    return (f"no {src} for {DURATION_S:g} s ({dropped} dropped, counted by the driver); drift held on the other "
            f"sources (position error <= {err * 100:.1f} cm)", f"- (fused again {back:.2f} s after)")


def _burst(r: DaemonRun, src: str, err: float) -> tuple[str, str]:
    n = _n(src)
    assert r.daemon.devices[DEVICE[src]].counters["delayed"] == n
    late = r.outcomes(src)["queue.late"]
    # all but the newest (younger than the fusion horizon when they arrive) are too old to fuse in order
    assert n - RATE_HZ[src] * HORIZON_S - 2 <= late < n
    t = r.first_outcome(src, "queue.late", after_s=START_S)
    assert t is not None and END_S <= t < END_S + 0.05
    return (f"{n} held samples arrive at once at the end: {late} refused as late (older than the 80 ms horizon, "
            f"counted), the newest {n - late} fused; drift held", f"{t - START_S:.2f} s (the burst's end)")


def _reorder(r: DaemonRun, src: str, err: float) -> tuple[str, str]:
    n = _n(src)
    back = r.outcomes(src)["queue.backwards"]
    assert back == n // 2
    t = r.first_outcome(src, "queue.backwards", after_s=START_S)
    assert t is not None and t - START_S < 0.1
    return (f"the older sample of each swapped pair refused as backwards ({back} of {n}, counted); drift held",
            f"{t - START_S:.3f} s to the first refusal")


def _extra_latency(r: DaemonRun, src: str, err: float) -> tuple[str, str]:
    n = _n(src)
    c = r.outcomes(src)
    # every delayed sample is past the horizon (late); the window's last ones arrive after newer on-time ones
    assert c["queue.late"] + c["queue.backwards"] == n and c["queue.late"] >= 0.9 * n
    t = r.first_outcome(src, "queue.late", after_s=START_S)
    assert t is not None and t - START_S < EXTRA_LATENCY_S + 0.1
    return (f"{c['queue.late']} refused as late, {c['queue.backwards']} as backwards (of {n}, counted); drift held "
            f"on the other sources (position error <= {err * 100:.1f} cm)", f"{t - START_S:.3f} s to the first refusal")


def _nonfinite(r: DaemonRun, src: str, err: float) -> tuple[str, str]:
    assert nonfinite_commands(r) == []
    if src == "d435i":
        # Images have no NaN (z16 depth marks holes with 0): the mock delivers the frames as they are.
        c = r.outcomes(src, START_S, END_S + 0.2)
        assert set(c) <= {"queued", "fused"} and c["fused"] >= _n(src) - 2
        return ("not applicable (a BGR/z16 image holds no NaN): frames unchanged, every fix fused", "-")
    n = _n(src)
    refused = r.outcomes(src)["queue.nonfinite"]
    assert refused == n
    t = r.first_outcome(src, "queue.nonfinite", after_s=START_S)
    assert t is not None and t - START_S < 0.05
    return (f"all {n} refused by the queue as non-finite (counted), none reaches the filter or a command; drift held",
            f"{t - START_S:.3f} s to the first refusal")


def _stuck(r: DaemonRun, src: str, err: float) -> tuple[str, str]:
    n = _n(src)
    est = r.daemon.pipeline.estimator
    if src in ("zed", "heading"):
        # A frozen pose / heading while the car turns at ~1.4 rad/s: the NIS gate rejects it within a few samples.
        stuck = r.outcomes(src, START_S, END_S + HORIZON_S)["rejected"]  # judged one horizon after they were true
        assert stuck >= 0.9 * n
        t = r.first_outcome(src, "rejected", after_s=START_S)
        assert t is not None and t - START_S < HORIZON_S + 0.05  # the verdict comes at the fusion horizon
        extra = ""
        if src == "zed":
            # each run of 50 rejections re-anchors the ZED frame (to the frozen pose): rejected again; after the
            # window the next runs re-anchor it to the real pose and it is fused again
            reframes = est.summary()["zed_reframes"]
            assert reframes >= 1
            live = r.outcomes(src, END_S + HORIZON_S)["rejected"]
            extra = (f"; the ZED frame, re-anchored {reframes} times on the frozen pose, rejects {live} live "
                     f"poses after it, then re-anchors and fuses again {_after(r, src):.2f} s after")
        return (f"{stuck} of {n} stuck values rejected by the NIS gate (counted){extra}; drift held",
                f"{t - START_S:.3f} s to the first rejection")
    if src == "gyro":
        # A steady circle has a constant yaw rate: a frozen gyro is almost right, and the gate would let it in; the
        # gyro fuser's stuck check (estimator.gyro_stuck_samples exact repeats) rejects it instead.
        limit = r.daemon.cfg.component("estimator").gyro_stuck_samples
        rejected = r.outcomes(src, START_S, END_S + HORIZON_S)["ignored.stuck"]
        assert rejected >= n - limit - 1 and est.summary()["gyro_stuck_rejected"] == rejected
        assert est.ignore_reasons.get("gyro.stuck") == rejected
        t = r.first_outcome(src, "ignored.stuck", after_s=START_S)
        assert t is not None and t - START_S < (limit + 2) / RATE_HZ[src] + HORIZON_S + 0.05
        return (f"{rejected} of {n} stuck values rejected after {limit} identical ones (counted as "
                f"gyro_stuck_rejected); fused again {_after(r, src):.2f} s after; drift held (position error <= "
                f"{err * 100:.1f} cm)", f"{t - START_S:.3f} s to the first rejection")
    # D435i: a replayed frame's fixes would look right in a steady circle around the anchor (constant range and
    # bearing) and the gate let them in; the pipeline refuses frozen frames (driftd/pipeline.py).
    p = r.daemon.pipeline
    assert p.frozen.frozen_frames == n
    assert r.outcomes(src, START_S + 0.15, END_S) == {}  # past the fixes in flight at the start: none at all
    t = r.t_s(p.frozen.frozen_since_ns) - START_S
    assert t < 0.1  # the first replayed frame, at its delivery (one period + the D435i's 40 ms)
    after = r.outcomes(src, END_S + 0.1)
    assert after["rejected"] <= 2 and after["fused"] >= 50  # the live frames after it are fused, no rejection run
    return (f"every replayed frame refused by the pipeline (frozen_frames {p.frozen.frozen_frames}, counted, no fixes "
            f"from them); drift held on the ZED (position error <= {err * 100:.1f} cm); live fixes fused again",
            f"{t:.3f} s to the first refused frame")


def test_a_replayed_frame_gives_no_fixes_and_a_live_one_does() -> None:
    """The fix the stuck-D435i row asked for, on data: same frame number or same image -> frozen, no detection."""
    from driftd.config import load
    from driftd.pipeline import Pipeline
    from hal.samples import RgbdFrame
    from hal.sim.render import BarrelRenderer, Cylinder, RenderParams

    renderer = BarrelRenderer(params=RenderParams(image_noise_sigma=3.0), rng=np.random.default_rng(1))
    barrel = (Cylinder(1.1, 0.0),)

    def frame(number: int, image=None) -> RgbdFrame:
        color, depth = image or renderer.render(0.0, 0.0, 0.0, barrel)
        return RgbdFrame(t_ns=number * 16_666_667, t_recv_ns=number * 16_666_667 + 40_000_000, frame_number=number,
                         color_bgr=color, depth_z16=depth)

    p = Pipeline(load(None, {"telemetry": {"enabled": False}}), 0)
    first = frame(1)
    assert len(p.detect_fixes(first)) == 1
    assert p.detect_fixes(first) == []  # the same frame again (same number)
    assert p.detect_fixes(frame(2, (first.color_bgr.copy(), first.depth_z16))) == []  # renumbered, same image
    assert len(p.detect_fixes(frame(3))) == 1  # a live frame: fixes again
    assert p.frames == 4 and p.frozen.frozen_frames == 2 and p.detections == 2
    assert p.frozen.frozen_since_ns == first.t_recv_ns


REACTIONS = {"dropout": _dropout, "burst": _burst, "reorder": _reorder, "extra_latency": _extra_latency,
             "nonfinite": _nonfinite, "stuck": _stuck}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("src", SOURCES)
def test_sensor_fault(src: str, kind: str, fault_row) -> None:
    r = _run(src, kind)
    err = _drift_held(r)
    reaction, latency = REACTIONS[kind](r, src, err)
    assert driven_without_fresh_estimate(r) == []
    assert nonfinite_commands(r) == []
    assert r.ends_safe()
    lost = unaccounted(r)
    assert lost == []
    fault_row(Row("sensors", f"{LABEL[src]} {KIND_TEXT[kind]}, {DURATION_S:g} s in steady drift", reaction, latency,
                  nothing_lost=not lost, ends_safe=r.ends_safe()))
