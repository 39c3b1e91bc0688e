"""systemd/install.sh into a temporary DESTDIR: the expected files with the expected modes, and a second run that
changes nothing (content, mode or time stamp)."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "systemd" / "install.sh"

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="install.sh needs bash")

EXPECTED_MODES = {
    "etc/driftd": 0o750,
    "etc/driftd/car.toml": 0o640,
    "etc/driftd/cmd.key": 0o600,
    "etc/driftd/router.env": 0o644,
    "etc/systemd/system/driftd.service": 0o644,
    "etc/systemd/system/driftd-router.service": 0o644,
    "etc/systemd/system/driftd-can@.service": 0o644,
    "etc/udev/rules.d/99-driftd.rules": 0o644,
    "opt/driftd/docs/deploy.md": 0o644,
}


def run_install(destdir: Path, *args: str, dry_env: bool = False) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("DESTDIR", "DRIFTD_INSTALL_DRY")}
    env["DESTDIR"] = str(destdir)
    if dry_env:
        env["DRIFTD_INSTALL_DRY"] = "1"
    return subprocess.run(
        ["bash", str(SCRIPT), *args], capture_output=True, text=True, env=env, timeout=60, check=False
    )


def tree(root: Path) -> dict[str, tuple[int, str, int]]:
    """path -> (mode, sha256 or 'dir', mtime ns) for everything under root."""
    out = {}
    for path in sorted(root.rglob("*")):
        st = path.lstat()
        digest = "dir" if path.is_dir() else hashlib.sha256(path.read_bytes()).hexdigest()
        out[str(path.relative_to(root))] = (st.st_mode & 0o7777, digest, st.st_mtime_ns)
    return out


@pytest.fixture
def config(tmp_path: Path) -> Path:
    cfg = tmp_path / "car.toml"
    cfg.write_text('[car]\nname = "test-car"\n')
    return cfg


def test_installs_expected_files_with_modes(tmp_path: Path, config: Path):
    dest = tmp_path / "root"
    result = run_install(dest, "--config", str(config))
    assert result.returncode == 0, result.stderr
    files = tree(dest)
    for rel, mode in EXPECTED_MODES.items():
        assert rel in files, f"{rel} not installed; got {sorted(files)}"
        assert files[rel][0] == mode, f"{rel}: mode {files[rel][0]:o}, want {mode:o}"
    assert (dest / "etc/driftd/car.toml").read_text() == config.read_text()
    assert (dest / "etc/systemd/system/driftd.service").read_text() == (REPO / "systemd/driftd.service").read_text()
    key = (dest / "etc/driftd/cmd.key").read_text()
    assert len(key) == 65 and key.endswith("\n") and int(key, 16) > 0  # 32 random bytes in hex


def test_second_run_changes_nothing(tmp_path: Path, config: Path):
    dest = tmp_path / "root"
    assert run_install(dest, "--config", str(config)).returncode == 0
    before = tree(dest)
    again = run_install(dest, "--config", str(config))
    assert again.returncode == 0, again.stderr
    assert tree(dest) == before
    assert "installed" not in again.stdout and "created" not in again.stdout


def test_edited_config_and_key_survive_and_drift_is_repaired(tmp_path: Path, config: Path):
    dest = tmp_path / "root"
    assert run_install(dest, "--config", str(config)).returncode == 0
    car = dest / "etc/driftd/car.toml"
    car.write_text('[car]\nname = "edited on the car"\n')
    key_before = (dest / "etc/driftd/cmd.key").read_text()
    unit = dest / "etc/systemd/system/driftd.service"
    unit.chmod(0o600)
    (dest / "etc/udev/rules.d/99-driftd.rules").write_text("# stale\n")
    other = tmp_path / "other.toml"
    other.write_text("[car]\n")
    result = run_install(dest, "--config", str(other), dry_env=True)
    assert result.returncode == 0, result.stderr
    assert car.read_text() == '[car]\nname = "edited on the car"\n'
    assert (dest / "etc/driftd/cmd.key").read_text() == key_before
    assert unit.stat().st_mode & 0o777 == 0o644
    assert (dest / "etc/udev/rules.d/99-driftd.rules").read_bytes() == (REPO / "systemd/99-driftd.rules").read_bytes()


def test_jetson_drop_in_only_when_asked(tmp_path: Path, config: Path):
    plain = tmp_path / "plain"
    assert run_install(plain, "--config", str(config)).returncode == 0
    assert not (plain / "etc/systemd/system/driftd.service.d").exists()  # DESTDIR: no auto-detection of the host
    jetson = tmp_path / "jetson"
    assert run_install(jetson, "--config", str(config), "--jetson").returncode == 0
    drop_in = jetson / "etc/systemd/system/driftd.service.d/jetson-gpu.conf"
    assert drop_in.stat().st_mode & 0o777 == 0o644
    assert drop_in.read_bytes() == (REPO / "systemd/jetson-gpu.conf").read_bytes()


def test_prefix_rewrites_the_units(tmp_path: Path, config: Path):
    dest = tmp_path / "root"
    assert run_install(dest, "--config", str(config), "--prefix", "/srv/car").returncode == 0
    text = (dest / "etc/systemd/system/driftd.service").read_text()
    assert "ExecStart=/srv/car/venv/bin/driftd run --config /etc/driftd/car.toml" in text
    assert "/opt/driftd" not in text
    assert (dest / "srv/car/docs/deploy.md").is_file()


def test_missing_config_fails_clearly_and_changes_nothing(tmp_path: Path):
    source = tmp_path / "checkout"
    (source / "systemd").mkdir(parents=True)
    for f in ("driftd.service", "driftd-router.service", "driftd-can@.service", "99-driftd.rules", "jetson-gpu.conf"):
        shutil.copy(REPO / "systemd" / f, source / "systemd" / f)
    dest = tmp_path / "root"
    result = run_install(dest, "--source", str(source))
    assert result.returncode != 0
    assert "config/car.toml" in result.stderr and "--config" in result.stderr
    assert not dest.exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--bogus"], "unknown option"),
        (["--config", "/nonexistent.toml"], "does not exist"),
        (["--can", "can0;reboot"], "not an interface name"),
        (["--prefix", "rel/dir"], "absolute path"),
    ],
)
def test_bad_arguments_are_refused(tmp_path: Path, args: list[str], message: str):
    result = run_install(tmp_path / "root", *args)
    assert result.returncode != 0
    assert message in result.stderr
    assert not (tmp_path / "root").exists()
