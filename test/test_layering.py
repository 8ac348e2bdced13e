"""The rooms of the code and their order, checked from the code's own imports (ast, nothing imported).

Rooms, lowest first; a module may import its own room and the rooms below it:

    core           vhmpc_ros.core            numerics, no ROS, no matplotlib
    msg_adapters   msg_adapters              ROS messages <-> numpy (core only)
    sim            sim_plant (not the node)  plant and disturbances (core only)
    ros            vhmpc_ros.ros, sim_plant.plant_node
    tools          vhmpc_ros.tools           CLI, demo, simulation, theory, plotting
    bench          bench                     benchmarks (source checkout only)

msg_adapters and sim sit side by side: neither imports the other.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("vhmpc_ros", "msg_adapters", "sim_plant", "bench")
ROOMS = ("core", "msg_adapters", "sim", "ros", "tools", "bench")
ALLOWED = {  # room -> rooms it may import (besides its own)
    "core": set(),
    "msg_adapters": {"core"},
    "sim": {"core"},
    "ros": {"core", "msg_adapters", "sim"},
    "tools": {"core", "msg_adapters", "sim", "ros"},
    "bench": {"core", "msg_adapters", "sim", "ros", "tools"},
}
# Third-party names a room must not import.
ROS_MODULES = ("rclpy", "rcl_interfaces", "rosgraph_msgs", "builtin_interfaces", "std_msgs")
FORBIDDEN = {
    "core": ROS_MODULES + ("matplotlib", "_msgs"),
    "msg_adapters": ("rclpy", "matplotlib"),
    "sim": ROS_MODULES + ("matplotlib", "_msgs"),
    "ros": ("matplotlib",),
}


def room_of(module: str) -> str | None:
    """Return the room of a project module (dotted name), None for a third-party one."""
    parts = module.split(".")
    if parts[0] == "vhmpc_ros":
        if len(parts) == 1:
            return "core"  # the package's __init__: no code of its own
        return {"core": "core", "ros": "ros", "tools": "tools"}.get(parts[1])
    if parts[0] == "msg_adapters":
        return "msg_adapters"
    if parts[0] == "sim_plant":
        return "ros" if module.startswith("sim_plant.plant_node") else "sim"
    if parts[0] == "bench":
        return "bench"
    return None


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def source_files() -> list[Path]:
    files = [p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))]
    assert len(files) > 40, "the packages were not found"
    return files


def imports_of(path: Path) -> list[tuple[int, str]]:
    """Return (line, module) of every import in a file, in functions too; relative ones resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    name = module_name(path) if path.is_relative_to(ROOT) else path.stem
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            out.append((node.lineno, base))
            # ``from pkg import module`` imports that module too.
            out += [(node.lineno, f"{base}.{alias.name}") for alias in node.names if alias.name != "*"]
    return out


def _violations() -> list[str]:
    bad = []
    for path in source_files():
        here = room_of(module_name(path))
        assert here is not None, path
        for line, target in imports_of(path):
            there = room_of(target)
            where = f"{path.relative_to(ROOT)}:{line} imports {target}"
            if there is not None and there != here and there not in ALLOWED[here]:
                bad.append(f"{where} ({here} -> {there})")
            top = target.split(".")[0]
            for name in FORBIDDEN.get(here, ()):
                if top == name or (name.startswith("_") and top.endswith(name)):
                    bad.append(f"{where} ({here} must not import {name})")
    return bad


def test_every_import_goes_down_the_rooms() -> None:
    assert _violations() == []


def test_the_room_graph_has_no_cycle() -> None:
    edges: dict[str, set[str]] = {room: set() for room in ROOMS}
    for path in source_files():
        here = room_of(module_name(path))
        for _line, target in imports_of(path):
            there = room_of(target)
            if there is not None and there != here:
                edges[here].add(there)
    # Repeatedly remove rooms that import nothing left; a cycle leaves rooms behind.
    left = dict(edges)
    while left:
        leaves = [room for room, deps in left.items() if not deps & set(left)]
        assert leaves, f"import cycle among rooms: {left}"
        for room in leaves:
            del left[room]


def test_the_checker_sees_an_upward_import(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from vhmpc_ros.tools import demo\n    import rclpy\n")
    assert (2, "vhmpc_ros.tools") in imports_of(bad) and (3, "rclpy") in imports_of(bad)
    assert room_of("sim_plant.plant_node") == "ros" and room_of("sim_plant.plant") == "sim"
    assert room_of("vhmpc_ros.core.params") == "core" and room_of("numpy") is None


def _module_level_calls(path: Path) -> list[str]:
    """Return the dotted names of calls made when the module is imported (not inside functions)."""
    tree = ast.parse(path.read_text())
    calls = []
    body = [n for n in tree.body if not isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))]
    for stmt in body:
        if isinstance(stmt, ast.If) and isinstance(stmt.test, ast.Compare):  # if __name__ == "__main__"
            continue
        for node in ast.walk(stmt):
            if isinstance(node, ast.Call):
                calls.append(ast.unparse(node.func))
    return calls


def _module_level_imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text())
    out = []
    for stmt in tree.body:
        if isinstance(stmt, ast.Import):
            out += [alias.name for alias in stmt.names]
        elif isinstance(stmt, ast.ImportFrom) and stmt.module:
            out += [stmt.module] + [f"{stmt.module}.{alias.name}" for alias in stmt.names]
    return out


def test_no_module_chooses_the_matplotlib_backend_or_edits_sys_path_at_import() -> None:
    # A tool that needs a backend chooses it when it runs (in a function), never on import.
    offenders = []
    for path in source_files():
        name = path.relative_to(ROOT)
        for call in _module_level_calls(path):
            if call in ("matplotlib.use", "sys.path.insert", "sys.path.append", "sys.path.extend"):
                offenders.append(f"{name}: {call} at import")
        if "matplotlib.pyplot" in _module_level_imports(path):
            offenders.append(f"{name}: imports pyplot at import (global backend state)")
        text = path.read_text()
        if "sys.path.insert" in text or "sys.path.append" in text:
            offenders.append(f"{name}: edits sys.path")
    assert offenders == []


@pytest.mark.parametrize("room", ["vhmpc_ros.core", "sim_plant.plant"])
def test_the_core_and_the_plant_load_without_ros_or_matplotlib(room: str) -> None:
    core = sorted(module_name(p) for p in (ROOT / "vhmpc_ros" / "core").glob("*.py"))
    modules = core if room == "vhmpc_ros.core" else ["sim_plant.plant", "sim_plant.disturbances"]
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}: importlib.import_module(name)\n"
        "loaded = sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'matplotlib') "
        "or m.endswith('_msgs') or m.startswith('vhmpc_ros.ros') or m.startswith('vhmpc_ros.tools'))\n"
        "print(loaded)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
