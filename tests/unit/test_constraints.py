"""constraints.txt pins every dependency pyproject.toml names, within pyproject's bounds, and the
.venv runs those versions (scripts/setup.sh installs with -c constraints.txt)."""

from __future__ import annotations

import tomllib
from importlib.metadata import version
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[2]


def _pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, _, ver = line.partition("==")
            assert ver, f"constraints.txt: {line!r} is not a NAME==VERSION pin"
            pins[canonicalize_name(name)] = ver
    return pins


def _requirements(extra: str | None) -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return [Requirement(r) for r in (project["optional-dependencies"][extra] if extra else project["dependencies"])]


def test_every_runtime_and_test_dependency_is_pinned_within_its_bounds():
    pins = _pins()
    for req in _requirements(None) + _requirements("test"):
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is in pyproject.toml but not pinned in constraints.txt"
        assert req.specifier.contains(pins[name], prereleases=True), f"{req.name}=={pins[name]} is outside {req.specifier}"


def test_the_environment_runs_the_pinned_versions_of_the_runtime_dependencies():
    pins = _pins()
    drift = {r.name: (version(r.name), pins[canonicalize_name(r.name)]) for r in _requirements(None)
             if version(r.name) != pins[canonicalize_name(r.name)]}
    assert not drift, f"installed != pinned: {drift}; run scripts/setup.sh (or pip install -c constraints.txt -e .)"
