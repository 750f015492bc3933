"""The shipped systemd unit, sysusers/tmpfiles entries and udev rules, checked by systemd's own tools."""

from __future__ import annotations

import configparser
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SYSTEMD = ROOT / "systemd"
UNIT = SYSTEMD / "courtside.service"
SHIPPED_EXEC = "/opt/courtside/.venv/bin/courtside"


def _unit_values(key: str) -> list[str]:
    values = []
    for line in UNIT.read_text().splitlines():
        if line.startswith(key + "="):
            values.append(line.split("=", 1)[1].strip())
    return values


def _installed_copy(tmp_path: Path) -> Path:
    """The unit as installed here: verify checks that ExecStart's binary exists."""
    courtside = Path(sys.executable).with_name("courtside")
    if not courtside.exists():
        pytest.skip("the courtside console script is not installed in this venv")
    text = UNIT.read_text()
    assert SHIPPED_EXEC in text
    out = tmp_path / "courtside.service"
    out.write_text(text.replace(SHIPPED_EXEC, str(courtside)))
    return out


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_analyze_verify_is_clean(tmp_path: Path) -> None:
    unit = _installed_copy(tmp_path)
    proc = subprocess.run(
        ["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60
    )
    # verify exits 0 even for unknown keys; any message about our file is a defect.
    ours = [l for l in (proc.stdout + proc.stderr).splitlines() if "courtside" in l]
    assert proc.returncode == 0, proc.stderr
    assert ours == [], "\n".join(ours)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_analyze_verify_catches_a_typo(tmp_path: Path) -> None:
    """Guards the test above: a broken unit must produce a message we would see."""
    unit = _installed_copy(tmp_path)
    unit.write_text(unit.read_text().replace("Type=notify", "Type=notfy"))
    proc = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert "notfy" in proc.stdout + proc.stderr


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_hardening_exposure_is_low(tmp_path: Path) -> None:
    unit = _installed_copy(tmp_path)
    proc = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", "--no-pager", str(unit)],
        capture_output=True, text=True, timeout=60,
    )
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+)", proc.stdout + proc.stderr)
    if m is None:
        pytest.skip("this systemd-analyze has no offline security analysis")
    assert float(m.group(1)) <= 3.0, proc.stdout


def test_unit_has_the_contract() -> None:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # type: ignore[assignment]
    parser.read_string(UNIT.read_text())
    svc = parser["Service"]
    assert svc["Type"] == "notify"
    assert svc["Restart"] == "on-failure"
    assert "78" in svc["RestartPreventExitStatus"].split()
    assert svc["User"] == "courtside"
    assert set(svc["SupplementaryGroups"].split()) >= {"video", "dialout", "plugdev"}
    assert svc["ProtectSystem"] == "strict"
    assert svc["ReadWritePaths"] == "/var/lib/courtside"
    assert svc["NoNewPrivileges"] == "yes" and svc["PrivateTmp"] == "yes"
    assert int(svc["WatchdogSec"].rstrip("s")) >= 4
    # Cameras must stay reachable under DevicePolicy=closed.
    allowed = " ".join(_unit_values("DeviceAllow"))
    for dev in ("char-video4linux", "char-ttyACM", "char-usb_device"):
        assert dev in allowed
    assert "BindsTo" not in parser["Unit"]
    # Capture runs above the default priority; the analysis process (nice 10 below it) stays positive-sum.
    assert int(svc["Nice"]) < 0


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None or shutil.which("systemd-tmpfiles") is None,
                    reason="systemd-sysusers/systemd-tmpfiles not installed")
def test_sysusers_and_tmpfiles_apply_into_a_scratch_root(tmp_path: Path) -> None:
    (tmp_path / "etc").mkdir()
    proc = subprocess.run(
        ["systemd-sysusers", f"--root={tmp_path}", str(SYSTEMD / "sysusers.d" / "courtside.conf")],
        capture_output=True, text=True, timeout=60,
    )
    if proc.returncode != 0 and "lock" in proc.stderr.lower():
        pytest.skip(f"systemd-sysusers cannot run here: {proc.stderr.strip()}")
    assert proc.returncode == 0, proc.stderr
    passwd = (tmp_path / "etc" / "passwd").read_text()
    group = (tmp_path / "etc" / "group").read_text()
    assert re.search(r"^courtside:x:\d+:\d+:.*:/var/lib/courtside:/usr/sbin/nologin$", passwd, re.M)
    for g in ("video", "dialout", "plugdev"):
        line = next(l for l in group.splitlines() if l.startswith(g + ":"))
        assert "courtside" in line.split(":")[3].split(",")
    proc = subprocess.run(
        ["systemd-tmpfiles", f"--root={tmp_path}", "--create", str(SYSTEMD / "tmpfiles.d" / "courtside.conf")],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    state = tmp_path / "var" / "lib" / "courtside"
    assert (state / "recordings").is_dir() and (state / "events").is_dir()
    assert state.stat().st_mode & 0o777 == 0o750


_UDEV_KEY = re.compile(
    r'^\s*(?P<key>[A-Z_]+)(\{(?P<attr>[A-Za-z0-9_]+)\})?\s*(?P<op>==|!=|\+=|-=|:=|=)\s*"(?P<val>[^"]*)"\s*$'
)
_UDEV_MATCH = {"SUBSYSTEM", "SUBSYSTEMS", "KERNEL", "KERNELS", "ATTR", "ATTRS", "ENV", "DRIVERS", "ACTION", "TAG"}
_UDEV_ASSIGN = {"SYMLINK", "GROUP", "MODE", "OWNER", "TAG", "ENV", "RUN"}


def _udev_rules() -> list[list[dict[str, str]]]:
    rules = []
    for line in (SYSTEMD / "99-courtside.rules").read_text().splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = []
        for chunk in line.split(","):
            m = _UDEV_KEY.match(chunk)
            assert m, f"not a udev key/value: {chunk!r} in {line!r}"
            d = m.groupdict()
            known = _UDEV_MATCH if d["op"] in ("==", "!=") else _UDEV_ASSIGN
            assert d["key"] in known, f"unknown udev key {d['key']} with {d['op']}"
            parts.append(d)
        rules.append(parts)
    return rules


def test_udev_rules_parse_and_cover_the_devices() -> None:
    rules = _udev_rules()
    flat = [{f"{p['key']}{p['op']}{p['val']}" for p in r} for r in rules]
    v4l = [r for r in flat if 'SUBSYSTEM==video4linux' in r]
    assert v4l and all("TAG+=systemd" in r for r in v4l)
    links = {p["val"] for r in rules for p in r if p["key"] == "SYMLINK"}
    assert {"courtside-button", "courtside-console"} <= links
    assert any("GROUP=plugdev" in r for r in flat)
