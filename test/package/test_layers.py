"""The package's import graph: layered, no circles, and no rclpy below ``relloc_ros.ros``."""

from __future__ import annotations

import ast
from pathlib import Path

PKG_DIR = Path(__file__).resolve().parents[2] / "relloc_ros"

#: Each sub-package imports only its own modules and those of lower layers.
LAYERS = {
    "version": 0,
    "core": 1,
    "kernels": 1,
    "solvers": 2,
    "sim": 2,
    "io": 2,
    "estimation": 3,
    "experiments": 4,
    "swarm": 4,
    "ros": 5,
}
#: Sub-packages that never import rclpy (or anything of ROS).
ROS_FREE = ("core", "kernels", "solvers", "sim", "io", "estimation", "experiments", "swarm")


def _module(path: Path) -> str:
    rel = path.relative_to(PKG_DIR.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Absolute module names imported anywhere in the file (function-level imports too)."""
    mod = _module(path)
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.add(target)
            out.update(f"{target}.{a.name}" for a in node.names)  # ``from pkg import module``
    return out


def _graph() -> dict[str, set[str]]:
    files = {_module(p): p for p in PKG_DIR.rglob("*.py")}
    # a module's own ancestor packages are loaded before it anyway: not an edge
    return {m: {i for i in _imports(p) if i in files and i != m and not m.startswith(i + ".")}
            for m, p in files.items()}


def _layer(mod: str) -> str:
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_every_module_belongs_to_a_layer() -> None:
    for mod in _graph():
        assert mod == "relloc_ros" or _layer(mod) in LAYERS, f"{mod}: add its sub-package to LAYERS"


def test_imports_only_go_down_or_stay_in_their_sub_package() -> None:
    bad = []
    for mod, deps in _graph().items():
        if mod == "relloc_ros":  # the package face re-exports the public API
            continue
        for dep in deps:
            if dep == "relloc_ros":
                bad.append(f"{mod} -> relloc_ros (import the defining module instead)")
            elif _layer(dep) != _layer(mod) and LAYERS[_layer(dep)] >= LAYERS[_layer(mod)]:
                bad.append(f"{mod} -> {dep}")
    assert not bad, bad


def test_no_import_circle() -> None:
    graph = _graph()
    state: dict[str, int] = {}

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for d in graph[m]:
            if state.get(d) == 1:
                raise AssertionError("circle: " + " -> ".join([*stack[stack.index(d):], d]))
            if d not in state:
                visit(d, [*stack, d])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [m])


def test_core_layers_never_import_ros() -> None:
    for p in PKG_DIR.rglob("*.py"):
        if _layer(_module(p)) in ROS_FREE:
            ros = {i for i in _imports(p) if i.split(".")[0] in ("rclpy", "rosidl_runtime_py", "rosbag2_py")
                   or i.endswith("_msgs") or "_msgs." in i}
            assert not ros, f"{p.relative_to(PKG_DIR)} imports {sorted(ros)}"
