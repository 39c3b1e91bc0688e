"""Config files (driftd/config.py) under arbitrary TOML text and structured hostile values.

Property: ``load`` / ``from_table`` return a config or raise ConfigError whose every problem names the file; a
hostile value at any key of the shipped config (wrong type, NaN, infinities, huge, negative, nested junk) is either
accepted as a finite value or refused naming that key (or, for a cross-field rule, its section); an unknown key at
any depth is refused naming its full path. The bugs fuzzing found each have a test below: a file that is not UTF-8
(UnicodeDecodeError), an ``extends`` name with a NUL byte (ValueError), arrays/inline tables nested a few thousand
deep (RecursionError), fixed-size arrays of any length or holding NaN (accepted, crashed at start-up), and
component cross-field rules (PID out_min < out_max, estimator lever arms) passed by check-config but refused at
start-up. Budget: tests/fuzz/fuzzkit.py.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
from fuzzkit import HOSTILE_NUMBERS, VALUES, fuzz, sim_config_table
from hypothesis import given
from hypothesis import strategies as st

from driftd.cli import main
from driftd.config import ConfigError, from_table, load

BASE = sim_config_table()


def _leaves(table: dict, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = []
    for k, v in table.items():
        if isinstance(v, dict):
            out.extend(_leaves(v, (*prefix, k)))
        out.append((*prefix, k))
    return out


LEAVES = sorted(_leaves(BASE))
TABLES = sorted({p[:-1] for p in LEAVES})
HOSTILE = (HOSTILE_NUMBERS | VALUES | st.floats() | st.integers(-(2**70), 2**70)
           | st.sampled_from(["", "nan", "inf", "-1", "x" * 300, "1979-05-27"]))


def _copy(table):
    return {k: _copy(v) if isinstance(v, dict) else v for k, v in table.items()}


def _set(table: dict, path: tuple[str, ...], value) -> dict:
    t = _copy(table)
    node = t
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return t


def _value_at(cfg, path: tuple[str, ...]):
    """The built value of ``path`` in a DaemonConfig (None when it cannot be followed)."""
    node = cfg.components.get(path[0]) if path[0] in cfg.components else getattr(cfg, path[0], None)
    rest = path[1:]
    if path[0] == "devices":
        dev = cfg.devices.get(path[1]) if len(path) > 1 else None
        if dev is None or len(path) < 4 or path[2] != "options":
            return None
        node, rest = dev.params, path[3:]
    for k in rest:
        if node is None or not dataclasses.is_dataclass(node):
            return None
        node = getattr(node, k, None)
    return node


def _all_finite(v) -> bool:
    if isinstance(v, float):
        return math.isfinite(v)
    if isinstance(v, tuple | list):
        return all(_all_finite(x) for x in v)
    if dataclasses.is_dataclass(v):
        return all(_all_finite(getattr(v, f.name)) for f in dataclasses.fields(v))
    return True


@fuzz(120)
@given(st.sampled_from(LEAVES), HOSTILE)
def test_a_hostile_value_at_any_key_is_finite_or_refused_naming_the_key(path, value):
    dotted = ".".join(path)
    try:
        cfg = from_table(_set(BASE, path, value), "fuzz.toml")
    except ConfigError as exc:
        assert exc.problems and all(p.startswith("fuzz.toml: ") for p in exc.problems)
        named = [p for p in exc.problems if dotted in p or p.startswith(f"fuzz.toml: {path[0]}")
                 or (len(path) > 1 and f"{path[0]}.{path[1]}" in p)]
        assert named, (dotted, exc.problems)
        return
    built = _value_at(cfg, path)
    assert _all_finite(built), (dotted, built)


@fuzz(60)
@given(st.sampled_from(TABLES), st.text(min_size=1, max_size=12), VALUES)
def test_an_unknown_key_at_any_depth_is_refused_with_its_full_path(table, key, value):
    path = (*table, key)
    node = BASE
    for k in table:
        node = node[k]
    if key in node or (table == ("devices",) and key in ("pose", "rgbd", "imu", "actuator")):
        return
    if len(table) == 2 and table[0] == "devices" and key in ("driver", "options"):
        return
    with pytest.raises(ConfigError) as exc:
        from_table(_set(BASE, path, value), "fuzz.toml")
    dotted = ".".join(path)
    assert any(dotted in p and "unknown" in p for p in exc.value.problems), (dotted, exc.value.problems)


@fuzz(120)
@given(st.text(max_size=300) | st.binary(max_size=300).map(lambda b: b.decode("latin-1")))
def test_any_text_loads_or_is_a_config_error_naming_the_file(tmp_path_factory, text):
    p = tmp_path_factory.getbasetemp() / "fuzz.toml"
    p.write_text(text, encoding="utf-8", errors="surrogateescape")
    try:
        load(p)
    except ConfigError as exc:
        assert all(str(p) in problem for problem in exc.problems)


@fuzz(100)
@given(st.binary(max_size=200))
def test_any_bytes_load_or_are_a_config_error(tmp_path_factory, data):
    p = tmp_path_factory.getbasetemp() / "fuzz-bytes.toml"
    p.write_bytes(data)
    with pytest.raises(ConfigError):
        load(p)  # never valid: no key file and authentication required, or not TOML/UTF-8 at all


# ---------------------------------------------------------------------------------------- the bugs fuzzing found

def _file(tmp_path, text: str | bytes, name: str = "bad.toml"):
    p = tmp_path / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return p


@pytest.mark.parametrize("data, needle", [
    (b'[car]\nid = "\xff"\n', "is not UTF-8 text"),
    ('x = ' + "[" * 3000 + "]" * 3000 + "\n", "nested too deep"),
    ('x = ' + "{a=" * 3000 + "1" + "}" * 3000 + "\n", "nested too deep"),
    ('x = ' + "[" * 40 + "]" * 40 + "\n", "nested more than"),
    ('extends = "a\\u0000b"\n', "bad file name"),
])
def test_unreadable_files_are_config_errors_with_exit_2(tmp_path, capsys, data, needle):
    p = _file(tmp_path, data)
    with pytest.raises(ConfigError, match=needle):
        load(p)
    assert main(["check-config", str(p)]) == 2
    assert needle in capsys.readouterr().err


def test_an_extends_base_that_is_not_utf8_is_named(tmp_path):
    _file(tmp_path, b"\xfe\xff", "base.toml")
    with pytest.raises(ConfigError, match=r"extends: .*base.toml is not UTF-8"):
        load(_file(tmp_path, 'extends = "base.toml"\n'))


AUTH_OFF = "[commands]\nallow_unauthenticated = true\n"


@pytest.mark.parametrize("value, needle", [
    ("[nan, 0.1]", "vehicle.zed_lever_m[0]: nan is not a finite number"),
    ("[0.1]", "vehicle.zed_lever_m: expected an array of 2 items, got 1"),
    ("[0.1, 0.2, 0.3]", "expected an array of 2 items, got 3"),
    ("[0.1, inf]", "vehicle.zed_lever_m[1]: inf is not a finite number"),
])
def test_fixed_size_arrays_are_checked_item_by_item(tmp_path, value, needle):
    with pytest.raises(ConfigError) as exc:
        load(_file(tmp_path, f"{AUTH_OFF}[vehicle]\nzed_lever_m = {value}\n"))
    assert any(needle in p for p in exc.value.problems), exc.value.problems


def test_component_cross_field_rules_are_config_errors_not_start_up_crashes(tmp_path):
    p = _file(tmp_path, f"anchors = []\n{AUTH_OFF}[controller.steering]\nout_min = 0.5\nout_max = -0.5\n")
    with pytest.raises(ConfigError) as exc:
        load(p)
    text = "\n".join(exc.value.problems)
    assert "controller.steering.out_min 0.5 must be < out_max -0.5" in text
    assert "anchors: at least one [[anchors]] entry is needed" in text
