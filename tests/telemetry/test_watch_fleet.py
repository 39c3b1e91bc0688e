"""The dashboard's data layer on data: per-car rows, rates from diag, circles, malformed messages counted."""

from __future__ import annotations

import math

import msgpack

from driftd.bus.watch import Fleet, render
from hal.units import NS_PER_S


def state(t_ns: int, **kw) -> bytes:
    body = {"schema": 1, "topic": "state", "t_ns": t_ns, "mode": "drift", "reason": "cmd_start",
            "x_m": 1.0, "y_m": 0.0, "speed_m_s": 2.0, "beta_rad": -1.38, "beta_ref_rad": -1.4, "e_beta_rad": 0.02,
            "radius_m": 1.01, "r_ref_m": 1.0, "centre_x_m": 0.0, "centre_y_m": 0.0}
    body.update(kw)
    return msgpack.packb(body)


def diag(t_ns: int, accepted: dict, **kw) -> bytes:
    return msgpack.packb({"schema": 1, "topic": "diag", "t_ns": t_ns, "mode": "drift",
                          "queue": {"accepted": accepted}, "deadline_misses": 0, "telemetry_dropped": 0, **kw})


def test_rows_per_car_with_state_fields_and_state_rate():
    f = Fleet()
    for k in range(201):  # 2 s at 100 Hz
        f.fold("driftd/a/state", state(k * NS_PER_S // 100), recv_ns=k)
    f.fold("driftd/b/state", state(0, mode="armed", beta_rad=float("nan")), recv_ns=0)
    a, b = f.rows()
    assert (a.car, b.car) == ("a", "b")
    assert a.mode == "drift" and a.beta_rad == -1.38 and a.r_ref_m == 1.0 and a.speed_m_s == 2.0
    assert math.isclose(a.state_rate_hz, 100.0, rel_tol=1e-6)
    assert b.mode == "armed" and math.isnan(b.beta_rad) and math.isnan(b.state_rate_hz)
    assert f.malformed == 0


def test_circles_counted_from_the_position_around_the_centre_while_drifting():
    f = Fleet()
    n = 400  # two full turns, 200 steps each, 10 ms apart
    for k in range(n + 1):
        a = 2 * math.pi * k / 200
        f.fold("driftd/a/state", state(k * NS_PER_S // 100, x_m=2 + math.cos(a), y_m=3 + math.sin(a),
                                       centre_x_m=2.0, centre_y_m=3.0), recv_ns=k)
    assert math.isclose(f.cars["a"].circles, 2.0, rel_tol=1e-9)
    # not counted while armed, nor across a gap longer than 0.5 s
    f.fold("driftd/a/state", state((n + 1) * NS_PER_S // 100, mode="armed", x_m=2.0, y_m=4.0, centre_x_m=2.0,
                                   centre_y_m=3.0), recv_ns=0)
    f.fold("driftd/a/state", state(10 * NS_PER_S, x_m=1.0, y_m=3.0, centre_x_m=2.0, centre_y_m=3.0), recv_ns=0)
    assert math.isclose(f.cars["a"].circles, 2.0, rel_tol=1e-9)


def test_source_rates_are_counter_differences_over_the_diag_time():
    f = Fleet()
    f.fold("driftd/a/diag", diag(10 * NS_PER_S, {"zed": 1000, "gyro": 2000}), recv_ns=0)
    assert f.cars["a"].rates_hz == {}
    f.fold("driftd/a/diag", diag(12 * NS_PER_S, {"zed": 1200, "gyro": 2400, "d435i": 60},
                                 commands={"refused": {"unauthenticated": 3, "replayed": 1}}), recv_ns=0)
    r = f.cars["a"]
    assert r.rates_hz == {"d435i": 30.0, "gyro": 200.0, "zed": 100.0}
    assert r.commands_refused == 4 and r.deadline_misses == 0


def test_fault_events_and_latched_states_are_listed_once():
    f = Fleet()
    ev = {"schema": 1, "topic": "event", "t_ns": 5, "kind": "mode_change", "from": "drift", "to": "stopping",
          "trigger": "failsafe_stop", "reason": "stale_estimate", "detail": ""}
    f.fold("driftd/a/event", msgpack.packb(ev), recv_ns=0)
    assert f.cars["a"].faults == []  # stopping is not a fault yet
    f.fold("driftd/a/event", msgpack.packb({**ev, "to": "fault"}), recv_ns=0)
    f.fold("driftd/a/state", state(6, mode="fault", reason="stale_estimate"), recv_ns=0)
    f.fold("driftd/a/state", state(7, mode="estop", reason="cmd_estop"), recv_ns=0)
    assert f.cars["a"].faults == ["stale_estimate", "cmd_estop"]


def test_malformed_messages_are_counted_and_ignored():
    f = Fleet()
    f.fold("driftd/a/state", state(1), recv_ns=0)
    bad = [
        ("driftd/a/state", b"\xc1garbage"),
        ("driftd/a/state", msgpack.packb([1, 2, 3])),
        ("driftd/a/state", state(2, beta_rad="x")),
        ("driftd/a/state", state(2, mode=3)),
        ("driftd/a/state", msgpack.packb({"schema": 2, "topic": "state", "t_ns": 3, "mode": "drift"})),
        ("driftd/a/state", msgpack.packb({"schema": 1, "topic": "diag", "t_ns": 3})),
        ("driftd/a/diag", diag(3, {"zed": "many"})),
        ("driftd/a/diag", msgpack.packb({"schema": 1, "topic": "diag", "t_ns": 3, "queue": 5})),
        ("driftd/a/event", msgpack.packb({"schema": 1, "topic": "event", "t_ns": 3, "to": None})),
        ("driftd/a/b/state", state(3)),
        ("other/a/state", state(3)),
    ]
    for key, payload in bad:
        assert f.fold(key, payload, recv_ns=0) is False, key
    assert f.malformed == len(bad) and f.messages == len(bad) + 1
    assert list(f.cars) == ["a"] and f.cars["a"].beta_rad == -1.38 and f.cars["a"].state_count == 1


def test_car_filter_and_render():
    f = Fleet("b")
    f.fold("driftd/a/state", state(1), recv_ns=0)
    f.fold("driftd/b/state", state(1, e_beta_rad=-0.031), recv_ns=0)
    assert list(f.cars) == ["b"] and f.malformed == 0
    text = render(f, now_ns=3 * NS_PER_S, endpoint="tcp/127.0.0.1:7448")
    assert "tcp/127.0.0.1:7448" in text and "-0.031" in text
    row = text.splitlines()[-1]
    assert row.startswith("b ") and "(drift)" in row  # 3 s without a message: shown stale
    assert "(no car seen yet" in render(Fleet(), 0)


def test_printable_escapes_terminal_controls_and_cuts():
    from driftd.bus.watch import printable

    assert printable("drift", 9) == "drift"
    assert printable("\x1b[2J\x1b[Hpwned", 40) == "\\x1b[2J\\x1b[Hpwned"
    assert printable("a\rb\nc\u202ed\u2028", 40) == "a\\x0db\\x0ac\\u202ed\\u2028"
    assert printable("x" * 50, 10) == "x" * 9 + "~"


def test_values_outside_their_plausible_range_show_as_invalid():
    f = Fleet()
    f.fold("driftd/a/diag", diag(10 * NS_PER_S, {"zed": 10**18}), recv_ns=0)
    f.fold("driftd/a/diag", diag(11 * NS_PER_S, {"zed": 0}, deadline_misses=-5), recv_ns=0)  # a counter "reset"
    f.fold("driftd/a/state", state(11 * NS_PER_S, beta_rad=1e300, speed_m_s=-3.0, radius_m=0.9), recv_ns=0)
    row = render(f, 0).splitlines()[-1]
    assert "-1000000000000000000" not in row and "e+" not in row and "1e300" not in row
    cells = row.split()
    assert cells[:2] == ["a", "drift"] and "0.900" in cells  # the plausible radius is shown
    assert cells.count("?") >= 4  # beta, speed, the zed rate, the misses


def test_the_car_table_is_bounded_and_silent_cars_are_evicted():
    f = Fleet(max_cars=8, evict_after_s=30.0)
    for k in range(100):
        f.fold("driftd/real/state", state(k * NS_PER_S // 100), recv_ns=k * 10)
        f.fold(f"driftd/spoof{k}/state", state(0), recv_ns=k * 10 + 1)
    assert len(f.cars) == 8 and "real" in f.cars and f.evicted == 100 - 7
    assert f.expire(now_ns=31 * NS_PER_S) == 8 and not f.cars and f.evicted == 101


def test_a_new_run_id_resets_the_cars_row():
    f = Fleet()
    for k in range(300):  # 3 s of drifting once around the centre, then an e-stop
        a = 2 * math.pi * k / 300
        f.fold("driftd/a/state", state(k * NS_PER_S // 100, run_id="run1", x_m=math.cos(a), y_m=math.sin(a)),
               recv_ns=k)
    f.fold("driftd/a/state", state(3 * NS_PER_S, run_id="run1", mode="estop", reason="cmd_estop"), recv_ns=300)
    f.fold("driftd/a/diag", diag(3 * NS_PER_S, {"zed": 300}, run_id="run1", deadline_misses=7), recv_ns=301)
    old = f.cars["a"]
    assert old.circles > 0.9 and old.faults == ["cmd_estop"] and old.deadline_misses == 7
    # the car restarts: real time, so its t_ns keeps growing; only the run id says it is another run
    f.fold("driftd/a/state", state(40 * NS_PER_S, run_id="run2", mode="armed", reason=""), recv_ns=400)
    new = f.cars["a"]
    assert (new.run_id, new.mode, new.circles, new.faults, new.deadline_misses) == ("run2", "armed", 0.0, [], None)
    assert new.state_count == 1 and f.restarts == 1 and f.malformed == 0
    assert "new runs 1" in render(f, 400)


def test_without_run_ids_a_state_time_that_goes_back_is_a_new_run():
    f = Fleet()
    f.fold("driftd/a/state", state(60 * NS_PER_S, mode="estop", reason="cmd_estop"), recv_ns=0)
    f.fold("driftd/a/event", msgpack.packb({"schema": 1, "topic": "event", "t_ns": 59 * NS_PER_S, "to": "estop",
                                            "reason": "cmd_estop"}), recv_ns=0)  # an event a little older: same run
    assert f.restarts == 0 and f.cars["a"].faults == ["cmd_estop"]
    f.fold("driftd/a/state", state(NS_PER_S, mode="disarmed", reason=""), recv_ns=0)  # virtual time starts at 1 s
    assert f.restarts == 1 and f.cars["a"].faults == [] and f.cars["a"].mode == "disarmed"


def test_a_malformed_message_with_another_run_id_resets_nothing():
    f = Fleet()
    f.fold("driftd/a/state", state(1, run_id="run1", mode="estop", reason="cmd_estop"), recv_ns=0)
    for bad in (state(2, run_id="run2", beta_rad="x"), state(2, run_id=7), state(2, run_id="r" * 65)):
        assert f.fold("driftd/a/state", bad, recv_ns=0) is False
    assert f.restarts == 0 and f.cars["a"].faults == ["cmd_estop"] and f.cars["a"].run_id == "run1"


def test_render_shows_the_reference_centre_and_radius_and_labels_the_totals():
    f = Fleet()
    f.fold("driftd/a/state", state(1, centre_x_m=0.5, centre_y_m=-1.25, r_ref_m=1.5), recv_ns=0)
    text = render(f, 0)
    head, units, row = text.splitlines()[-3:]
    assert "+0.50,-1.25" in row.split() and "1.500" in row.split()
    assert head.split()[:4] == ["car", "mode", "circles", "beta"] and units.split()[0] == "total"
    assert "total: over the car's current run" in text and "since this dashboard started" in text


def test_render_while_waiting_for_a_session_says_why():
    text = render(Fleet(), 0, "tcp/127.0.0.1:1", waiting="nothing answers on tcp/127.0.0.1:1")
    assert text.splitlines()[-1] == "(waiting: nothing answers on tcp/127.0.0.1:1)"
