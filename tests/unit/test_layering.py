"""The data flows one way: driver → recorder → analysis → outputs → daemon/console.

A module may import from the stages before it, never after; and the product imports `hw_mocks`
only where the user asks for simulation. This reads every import (top-level and inside functions)
with `ast`, so a new import that breaks the flow fails here.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# Stage of each package prefix (longest prefix wins). Utilities at stage 0 are usable anywhere.
STAGES: dict[str, int] = {
    "appliance.errors": 0,
    "appliance.log": 0,
    "appliance.units": 0,
    "appliance.config": 0,
    "drivers": 1,
    "firmware_bridge": 1,  # a device too: the button box
    "appliance.recording": 2,
    "appliance.analysis": 3,
    "appliance.outputs": 4,
    "appliance.console": 5,
    "appliance.daemon": 5,
    "appliance.demo": 6,
    "appliance.cli": 6,
    "appliance.cli_config": 6,
}

# Product modules allowed to import hw_mocks: each one is reached only when the user asks for
# simulation (a camera with driver = "mock", `--sim`, `courtside sim`, `make demo`), lazily.
SIMULATION_ENTRY_POINTS = {
    "drivers.factory",  # driver = "mock"
    "drivers.cli_cameras",  # courtside cameras --sim
    "firmware_bridge.cli_button",  # courtside button --sim
    "appliance.daemon.sim",  # [trigger] port = "sim", mock cameras
    "appliance.demo",  # make demo
}


def _stage(module: str) -> int | None:
    if module.rsplit(".", 1)[-1].startswith("cli_"):
        return 6  # a subcommand is an entry point: it may call any stage
    best: tuple[int, int] | None = None
    for prefix, stage in STAGES.items():
        if module == prefix or module.startswith(prefix + "."):
            if best is None or len(prefix) > best[0]:
                best = (len(prefix), stage)
    return None if best is None else best[1]


def _modules() -> list[tuple[str, Path]]:
    out = []
    for pkg in ("appliance", "drivers", "firmware_bridge"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out.append((".".join(parts), path))
    return out


def _imports(path: Path, module: str) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative import: resolve against the package
                base = module.split(".")[: -node.level] if not path.name == "__init__.py" else module.split(".")[: len(module.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.append((node.lineno, name))
    return found


MODULES = _modules()


@pytest.mark.parametrize("module,path", MODULES, ids=[m for m, _ in MODULES])
def test_imports_flow_one_way(module: str, path: Path) -> None:
    own = _stage(module)
    bad = []
    for lineno, name in _imports(path, module):
        if name.startswith("hw_mocks") and module not in SIMULATION_ENTRY_POINTS:
            bad.append(f"line {lineno}: imports {name} (simulation) outside a simulation entry point")
        target = _stage(name)
        if own is not None and target is not None and target > own:
            bad.append(f"line {lineno}: stage {own} imports {name} from later stage {target}")
    assert not bad, f"{module}:\n" + "\n".join(bad)


def test_every_product_module_has_a_stage() -> None:
    missing = [m for m, _ in MODULES if _stage(m) is None and m not in ("appliance",)]
    assert not missing, f"add these to STAGES: {missing}"
