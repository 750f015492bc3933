"""Config: every kind of error is reported with its key path, all at once; the examples load."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from appliance.config import Config, describe, load_config, parse_config
from appliance.errors import EXIT_CONFIG, ConfigError

ROOT = Path(__file__).resolve().parents[2]


def _problems(data: dict) -> list[str]:
    with pytest.raises(ConfigError) as info:
        parse_config(data)
    return info.value.problems


def test_example_config_loads() -> None:
    cfg = load_config(ROOT / "examples" / "courtside.toml")
    assert isinstance(cfg, Config)
    assert cfg.cameras[0].name == "side"
    assert cfg.cameras[0].exposure_us == 2000.0
    assert cfg.trigger.before_s == 3.0


def test_defaults_are_valid() -> None:
    cfg = parse_config({})
    assert cfg.cameras == []
    assert cfg.court.line_touch == "in"


def test_unknown_key_names_path_and_allowed_keys() -> None:
    (p,) = _problems({"court": {"line_wdth_mm": 50}})
    assert p.startswith("court.line_wdth_mm: unknown key")
    assert "line_width_mm" in p


def test_unknown_section() -> None:
    (p,) = _problems({"recorder": {}})
    assert p.startswith("recorder: unknown key")


def test_wrong_type_names_key_and_value() -> None:
    (p,) = _problems({"court": {"line_width_mm": "fifty"}})
    assert p == "court.line_width_mm: 'fifty' is not a number"


def test_bool_is_not_a_number() -> None:
    (p,) = _problems({"court": {"line_width_mm": True}})
    assert "is not a number" in p


def test_out_of_range_names_allowed_range() -> None:
    (p,) = _problems({"cameras": [{"name": "a", "driver": "mock", "fps": 5000}]})
    assert p == "cameras[0].fps: 5000 is too large; allowed: 1..1000"


def test_bad_choice_lists_choices() -> None:
    (p,) = _problems({"court": {"line_touch": "maybe"}})
    assert p == "court.line_touch: 'maybe' is not allowed; allowed: 'in', 'out'"


def test_all_errors_reported_at_once() -> None:
    problems = _problems(
        {
            "cameras": [{"name": "x", "driver": "v4l2", "gain_db": -3, "bogus": 1}],
            "court": {"line_touch": 3},
            "trigger": {"before_s": 0},
        }
    )
    paths = sorted(p.split(":")[0] for p in problems)
    assert paths == [
        "cameras[0].address",
        "cameras[0].bogus",
        "cameras[0].gain_db",
        "court.line_touch",
        "trigger.before_s",
    ]


def test_duplicate_camera_names() -> None:
    problems = _problems({"cameras": [{"name": "a", "driver": "mock"}, {"name": "a", "driver": "mock"}]})
    assert any("used by more than one camera" in p for p in problems)


def test_cameras_must_be_array_of_tables() -> None:
    (p,) = _problems({"cameras": {"name": "a"}})
    assert p.startswith("cameras: expected a list of tables")


def test_nested_sim_table() -> None:
    cfg = parse_config({"cameras": [{"name": "a", "driver": "mock", "sim": {"seed": 7, "viewpoint": "b"}}]})
    assert cfg.cameras[0].sim.seed == 7
    (p,) = _problems({"cameras": [{"name": "a", "driver": "mock", "sim": {"viewpoint": "z"}}]})
    assert p.startswith("cameras[0].sim.viewpoint:")


def test_toml_syntax_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[court\nline_width_mm = 5\n")
    with pytest.raises(ConfigError) as info:
        load_config(bad)
    assert "not valid TOML" in info.value.message


def test_missing_file_says_what_to_do(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(tmp_path / "nope.toml")
    assert "examples/courtside.toml" in (info.value.hint or "")


def test_describe_lists_every_leaf() -> None:
    keys = {k for k, _, _ in describe()}
    assert "cameras[].exposure_us" in keys and "recording.gop_s" in keys and "court.line_touch" in keys


def test_cli_exit_codes(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[court]\nline_touch = "maybe"\nfoo = 1\n')
    exe = [sys.executable, "-m", "appliance.cli"]
    ok = subprocess.run(exe + ["config", "check", str(ROOT / "examples" / "courtside.toml")], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    res = subprocess.run(exe + ["config", "check", str(bad)], capture_output=True, text=True)
    assert res.returncode == EXIT_CONFIG
    assert "court.line_touch" in res.stderr and "court.foo" in res.stderr
    assert "Traceback" not in res.stderr
    usage = subprocess.run(exe + ["config", "frobnicate"], capture_output=True, text=True)
    assert usage.returncode == 2


def test_per_module_log_levels_are_checked() -> None:
    cfg = parse_config({"logging": {"modules": {"appliance.recording": "debug"}}})
    assert cfg.logging.modules == {"appliance.recording": "debug"}
    (p,) = _problems({"logging": {"modules": {"appliance.recording": "loud"}}})
    assert p.startswith("logging.modules.appliance.recording: 'loud' is not allowed")


def test_a_heartbeat_timeout_shorter_than_aravis_heartbeat_is_refused() -> None:
    base = {"cameras": [{"name": "far", "driver": "aravis", "address": "192.168.50.10"}]}
    assert parse_config(base).cameras[0].heartbeat_timeout_ms == 0
    base["cameras"][0]["heartbeat_timeout_ms"] = 8000
    assert parse_config(base).cameras[0].heartbeat_timeout_ms == 8000
    base["cameras"][0]["heartbeat_timeout_ms"] = 500
    (problem,) = _problems(base)
    assert problem.startswith("cameras[0].heartbeat_timeout_ms: 500 is too short; allowed: 0 (the camera's own) or at least 2000")
