"""The layers of the code base, as the README's map draws them, hold: a module imports only
from its own layer or below (function-local imports included), and no import cycle.

    0 control core     swarm.core
    1 simulator, fault layer, wire protocol      world, faults, swarm.wire
    2 engines, outputs                            swarm.engines, swarm.output
    3 multi-process runtime, monitor              swarm.runtime, swarm.monitor
    4 apps                                        swarm.cli, swarm.experiment, swarm.run, swarm.__main__
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = [("swarm.core", 0), ("world", 1), ("faults", 1), ("swarm.wire", 1), ("swarm.engines", 2),
          ("swarm.output", 2), ("swarm.runtime", 3), ("swarm.monitor", 3), ("swarm.cli", 4),
          ("swarm.experiment", 4), ("swarm.run", 4), ("swarm.__main__", 4), ("swarm", 4)]
# what the control core may use beside the standard library
CORE_THIRD_PARTY = {"numpy"}
# and, in one module each, a numerical library without I/O: the safety filter's QP solver
CORE_SOLVERS = {"swarm.core.agent.safety": {"clarabel", "scipy"}}


def layer(mod: str) -> int | None:
    for prefix, n in LAYERS:
        if mod == prefix or mod.startswith(prefix + "."):
            return n
    return None


def modules() -> dict[str, Path]:
    out = {}
    for pkg in ("swarm", "world", "faults"):
        for p in (ROOT / pkg).rglob("*.py"):
            parts = list(p.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = p
    return out


def imports(path: Path) -> list[tuple[str, bool]]:
    """(module, at top level) of every import of a file (relative imports resolved)."""
    tree = ast.parse(path.read_text())
    top = {id(n) for n in tree.body}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, id(node) in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}: relative import (use absolute ones)"
            if node.module:
                out.append((node.module, id(node) in top))
    return out


MODULES = modules()


@pytest.mark.parametrize("mod", sorted(MODULES))
def test_imports_point_down(mod: str) -> None:
    mine = layer(mod)
    assert mine is not None, f"{mod} is in no layer of the map"
    for dep, _ in imports(MODULES[mod]):
        theirs = layer(dep)
        if theirs is None:  # third party or standard library
            if mine == 0:
                root = dep.split(".")[0]
                allowed = CORE_THIRD_PARTY | CORE_SOLVERS.get(mod, set())
                assert root in allowed or root in __import__("sys").stdlib_module_names, (
                    f"the control core imports {dep}")
            continue
        assert theirs <= mine, f"{mod} (layer {mine}) imports {dep} (layer {theirs})"


def test_no_import_cycles() -> None:
    graph = {m: {d for d, top in imports(p) if top and d in MODULES} for m, p in MODULES.items()}
    state: dict[str, int] = {}

    def visit(m: str, chain: list[str]) -> None:
        if state.get(m) == 2:
            return
        assert state.get(m) != 1, "import cycle: " + " -> ".join(chain[chain.index(m):] + [m])
        state[m] = 1
        for d in sorted(graph[m]):
            visit(d, chain + [m])
        state[m] = 2

    for m in sorted(graph):
        visit(m, [])


def test_the_map_covers_the_tree() -> None:
    assert len(MODULES) > 40
    assert {layer(m) for m in MODULES} == {0, 1, 2, 3, 4}


@pytest.mark.parametrize("mod", ["swarm.cli", "swarm.runtime.agent_proc", "world.node",
                                 "swarm.runtime.router"])
def test_processes_that_do_not_filter_do_not_load_the_solvers(mod: str) -> None:
    """Clarabel and scipy (about 30 MiB of RSS per process) are imported when a safety
    filter or a large neighbour sensor is made, not by importing a process's module: a
    paper scenario's agents, its world and the router do not carry them."""
    code = f"import sys, {mod}; print(sorted(m for m in ('scipy', 'clarabel') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.strip() == "[]", out.stdout
