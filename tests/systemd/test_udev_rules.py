"""Static checks of systemd/99-driftd.rules (udevadm verify needs systemd >= 253; the car runs 245-252)."""

from __future__ import annotations

import re
from pathlib import Path

RULES = Path(__file__).resolve().parents[2] / "systemd" / "99-driftd.rules"

TOKEN = re.compile(r'^(?P<key>[A-Z_]+)(\{(?P<attr>[^}]+)\})?(?P<op>==|!=|\+=|-=|:=|=)"(?P<value>[^"]*)"$')
MATCH_KEYS = {"ACTION", "SUBSYSTEM", "SUBSYSTEMS", "KERNEL", "DRIVER", "ATTR", "ATTRS", "ENV", "TEST"}
ASSIGN_KEYS = {"SYMLINK", "GROUP", "MODE", "ENV", "ATTR"}


def _rules(include_commented: bool = False) -> list[list[dict[str, str]]]:
    out = []
    for raw in RULES.read_text().splitlines():
        line = raw.strip()
        if include_commented and re.match(r"#[A-Z]", line):  # a rule commented out as an alternative
            line = line[1:]
        if not line or line.startswith("#"):
            continue
        tokens = []
        for tok in (t.strip() for t in line.split(", ")):
            m = TOKEN.match(tok)
            assert m, f"malformed udev token {tok!r} in line {raw!r}"
            tokens.append(m.groupdict())
        out.append(tokens)
    return out


def test_every_rule_is_well_formed():
    rules = _rules(include_commented=True)
    assert len(rules) >= 10
    for tokens in rules:
        assert any(t["op"] == "==" for t in tokens), tokens  # a rule without a match applies to every device
        for t in tokens:
            keys = MATCH_KEYS if t["op"] in ("==", "!=") else ASSIGN_KEYS
            assert t["key"] in keys, t
            if t["key"] == "MODE":
                assert re.fullmatch(r"0[0-7]{3}", t["value"]), t
                assert int(t["value"], 8) & 0o007 == 0, f"world access: {t}"  # group access only
            if t["key"] == "GROUP":
                assert t["value"] in {"dialout", "video", "plugdev"}, t


def _by_symlink() -> dict[str, dict[str, str]]:
    found = {}
    for tokens in _rules():
        d = {f"{t['key']}{{{t['attr']}}}" if t["attr"] else t["key"]: t["value"] for t in tokens}
        if "SYMLINK" in d:
            found[d["SYMLINK"]] = d
    return found


def test_stable_names_and_ids():
    links = _by_symlink()
    assert links["vesc"]["ATTRS{idVendor}"] == "0483" and links["vesc"]["ATTRS{idProduct}"] == "5740"
    assert links["imu"]["ATTRS{idVendor}"] == "10c4" and links["imu"]["ATTRS{idProduct}"] == "ea60"
    assert links["zed"]["ATTRS{idVendor}"] == "2b03" and links["zed"]["ATTRS{idProduct}"] == "f780"
    assert links["vesc"]["GROUP"] == links["imu"]["GROUP"] == "dialout"
    assert links["vesc"]["ENV{ID_MM_DEVICE_IGNORE}"] == "1"  # ModemManager must not probe the ESC


def test_realsense_is_accessible_to_the_service_groups():
    realsense = [
        {t["key"]: t["value"] for t in tokens}
        for tokens in _rules()
        if any(t["attr"] == "idProduct" and t["value"] == "0b3a" for t in tokens)
    ]
    groups = {r.get("GROUP") for r in realsense} - {None}
    assert groups == {"plugdev", "video"}
