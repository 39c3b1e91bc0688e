"""The run summary's figures on data with known answers."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from driftd.summary import SummaryCollector, empty, format_table


def truth(x: float, y: float, beta: float) -> SimpleNamespace:
    return SimpleNamespace(x_m=x, y_m=y, beta_rad=beta)


def est(x: float, y: float, beta: float) -> SimpleNamespace:
    return SimpleNamespace(x_m=x, y_m=y, beta_rad=beta, valid=True)


def test_circles_and_errors_on_a_known_trajectory():
    c = SummaryCollector(centre_x_m=1.0, centre_y_m=-2.0, radius_m=1.0, beta_ref_rad=-1.4)
    n = 1000
    for k in range(n + 1):  # 2.5 turns at radius 1.1, beta 0.01 off, estimate 2 cm off radially
        a = 2.5 * 2 * math.pi * k / n
        c.add(k, truth(1.0 + 1.1 * math.cos(a), -2.0 + 1.1 * math.sin(a), -1.39),
              est(1.0 + 1.12 * math.cos(a), -2.0 + 1.12 * math.sin(a), -1.395))
    assert c.circles() == pytest.approx(2.5, abs=1e-3)
    t = c.truth_block()
    assert t["radius_error_median_m"] == pytest.approx(0.1, abs=1e-6)
    assert t["sideslip_error_median_rad"] == pytest.approx(0.01, abs=1e-6)
    assert t["centre_offset_m"] == pytest.approx(0.0, abs=1e-6)
    e = c.estimate_block()
    assert e["position_error_median_m"] == pytest.approx(0.02, abs=1e-6)
    assert e["radius_error_median_m"] == pytest.approx(0.02, abs=1e-6)
    assert e["sideslip_error_median_rad"] == pytest.approx(0.005, abs=1e-6)


def test_empty_summary_has_every_key_null():
    s = empty()
    assert s["schema"] == 1
    assert set(s) == {"schema", "sim_duration_s", "wall_s", "seed", "circles", "truth", "estimate", "control",
                      "estimator", "mode_final", "faults", "process", "recording"}
    assert all(v is None for v in s["truth"].values())
    assert "truth.radius_error_median_m" in format_table(s)


def test_empty_control_and_process_blocks_list_every_key():
    s = empty()
    assert set(s["control"]) == {"rate_hz", "period_error_p99_ms", "deadline_misses", "tick_compute_p50_ms",
                                 "tick_compute_p99_ms", "sensor_to_command_p50_ms", "sensor_to_command_p99_ms"}
    assert set(s["process"]) == {"cpu_user_s", "cpu_system_s", "cpu_share", "rss_peak_mb", "sim_cpu_share"}
    assert all(v is None for v in (*s["control"].values(), *s["process"].values()))


def test_process_block_is_cpu_seconds_over_wall_seconds():
    from driftd.runtime import process_block

    ru0 = SimpleNamespace(ru_utime=1.0, ru_stime=0.5, ru_maxrss=0)
    ru1 = SimpleNamespace(ru_utime=4.0, ru_stime=1.5, ru_maxrss=204_800)
    p = process_block(ru0, ru1, 10 * 1_000_000_000)  # type: ignore[arg-type]
    assert p == {"cpu_user_s": 3.0, "cpu_system_s": 1.0, "cpu_share": 0.4, "rss_peak_mb": 200.0, "sim_cpu_share": None}


def test_a_long_window_is_thinned_uniformly_to_bounded_memory():
    full = SummaryCollector(radius_m=1.0, beta_ref_rad=-1.4)
    small = SummaryCollector(radius_m=1.0, beta_ref_rad=-1.4, max_rows=64)
    n = 5000
    for k in range(n):  # 4 turns; the radius error grows along the run, so a biased thinning would show
        a = 4 * 2 * math.pi * k / n
        r = 1.0 + 0.1 * k / n
        for c in (full, small):
            c.add(k, truth(r * math.cos(a), r * math.sin(a), -1.4 + 0.02 * k / n),
                  est(r * math.cos(a), r * math.sin(a), -1.4))
    assert len(full.rows) == n and len(small.rows) <= 64
    assert small.rows[:, 0].tolist() == list(range(0, n, small._stride))[: len(small.rows)]  # every stride-th tick
    assert small.circles() == full.circles() == pytest.approx(4.0, abs=1e-3)
    ts, tf = small.truth_block(), full.truth_block()
    assert ts["radius_error_median_m"] == pytest.approx(tf["radius_error_median_m"], abs=0.003)
    assert ts["sideslip_error_mean_rad"] == pytest.approx(tf["sideslip_error_mean_rad"], abs=0.001)
    assert small.estimate_block()["sideslip_error_median_rad"] == pytest.approx(
        full.estimate_block()["sideslip_error_median_rad"], abs=0.001)
