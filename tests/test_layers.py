"""The layers of the code, enforced: which package may import which (on every import statement, also those
inside functions), and what importing the flying app and the emulated autopilot loads.

    offboard.kernel    frames, model, trajectory, mission, errors, the MAVLink codec and PX4 vocabulary
        ^
    offboard.control   the law (82) and its period          sim_bridge   the emulated autopilot and world
        ^                                                         ^
    offboard.log, offboard.metrics                                |
        ^                                                         |
    offboard.fly (the app)        offboard.sim (offline simulation: the only door into sim_bridge)
        ^                                 ^
    offboard.cli, offboard.review, offboard.preflight, offboard.console, offboard.app
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("offboard", "sim_bridge")
# layer -> the project's modules it may import (prefixes); a module's own layer is always allowed
ALLOWED: dict[str, tuple[str, ...]] = {
    "offboard": (),  # the package's own __init__ (its version)
    "offboard.kernel": (),
    "offboard.control": ("offboard.kernel",),
    "offboard.metrics": ("offboard.kernel",),
    "offboard.console": ("offboard.kernel", "offboard.metrics"),
    "offboard.log": ("offboard.kernel", "offboard.metrics", "offboard.__init__"),
    "offboard.preflight": ("offboard.kernel", "offboard.control"),
    "offboard.fly": ("offboard.kernel", "offboard.control", "offboard.log", "offboard.metrics", "offboard.console"),
    "offboard.app": ("offboard.fly",),
    "offboard.sim": ("offboard.kernel", "offboard.control", "offboard.log", "offboard.metrics", "offboard.console",
                     "sim_bridge"),
    "offboard.campaign": ("offboard.kernel", "offboard.control", "offboard.preflight", "offboard.sim"),
    "offboard.review": ("offboard.kernel", "offboard.control", "offboard.log", "offboard.metrics"),
    "offboard.cli": ("offboard",),
    "sim_bridge": ("offboard.kernel",),
}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer_of(module: str) -> str:
    return max((layer for layer in ALLOWED if module == layer or module.startswith(layer + ".")), key=len)


def imports_of(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import of the project's modules in a file, relative imports resolved."""
    found = []
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1] + ([base] if base else []))
            if base == "offboard":  # from offboard import x: the module offboard.x, or the package's own names
                found += [(node.lineno, f"offboard.{alias.name}" if (ROOT / "offboard" / alias.name).exists()
                           or (ROOT / "offboard" / f"{alias.name}.py").exists() else "offboard.__init__")
                          for alias in node.names]
            else:
                found += [(node.lineno, f"{base}.{alias.name}") for alias in node.names]
    return [(line, name) for line, name in found if name.split(".")[0] in PROJECT]


SOURCES = sorted(p for package in PROJECT for p in (ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_respect_the_layers(path: Path) -> None:
    module = module_name(path)
    layer = layer_of(module)
    allowed = (layer, *ALLOWED[layer])
    bad = [f"{path.relative_to(ROOT)}:{line}: {layer} imports {name}" for line, name in imports_of(path)
           if not any(name == a or name.startswith(a + ".") for a in allowed)]
    assert not bad, "\n".join(bad)


def test_only_the_simulation_package_imports_the_bridge() -> None:
    importers = {module_name(p) for p in SOURCES if p.parts[len(ROOT.parts)] == "offboard"
                 and any(name.startswith("sim_bridge") for _, name in imports_of(p))}
    assert importers and all(m.startswith("offboard.sim.") for m in importers), importers


def loaded_after(statement: str) -> set[str]:
    code = f"import sys; {statement}; print('\\n'.join(sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return set(out.split())


def test_the_flying_app_loads_no_emulator() -> None:
    for statement in ("import offboard.app", "import offboard.fly.app", "import offboard.fly.sitl"):
        assert not {m for m in loaded_after(statement) if m.split(".")[0] == "sim_bridge"}, statement


def test_the_emulated_autopilot_loads_no_casadi_and_no_app() -> None:
    loaded = loaded_after("import sim_bridge.autopilot")
    assert "casadi" not in loaded
    assert {m for m in loaded if m.startswith("offboard.")} <= {m for m in loaded if m.startswith("offboard.kernel")}


def test_commands_import_no_plotting_and_no_integrator_until_they_use_them() -> None:
    """matplotlib (about 0.5 s to import) and scipy's integrators and optimisers (0.4 s) load where a figure is
    drawn or the continuous loop runs, not with the command's modules (start-up of check, sim --rate, fly, review
    --metrics)."""
    for statement in ("import offboard.cli", "import offboard.review", "import offboard.sim.command",
                      "import offboard.preflight", "import offboard.fly.app", "import offboard.sim.closed_loop"):
        heavy = {m for m in loaded_after(statement) if m.split(".")[0] == "matplotlib"
                 or m.startswith(("scipy.integrate", "scipy.optimize", "scipy.signal"))}
        assert not heavy, (statement, sorted(heavy)[:5])
