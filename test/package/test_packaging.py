"""Package hygiene: every import of the package is a declared dependency; every requirement has a tested pin."""

from __future__ import annotations

import ast
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

#: Third-party modules imported by the package -> (rosdep key in package.xml or None for pip-only, pip name).
PYTHON_DEPS: dict[str, tuple[str | None, str]] = {
    "numpy": ("python3-numpy", "numpy"),
    "scipy": ("python3-scipy", "scipy"),
    "matplotlib": ("python3-matplotlib", "matplotlib"),
    "PIL": ("python3-pil", "pillow"),
    "tqdm": ("python3-tqdm", "tqdm"),
    "clarabel": (None, "clarabel"),
    "rosbags": (None, "rosbags"),
    "numba": (None, "numba"),
    "llvmlite": (None, "llvmlite"),
}
#: ROS 2 packages come from the ``ros`` extra's wheels (rclpy, common interfaces) and are package.xml keys.
ROS_MODULE = re.compile(r"^(rclpy|\w+_msgs|\w+_interfaces)$")


def _package_imports() -> set[str]:
    """Top-level names of every absolute import under relloc_ros/ that is neither stdlib nor the package."""
    names: set[str] = set()
    for path in (ROOT / "relloc_ros").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return {n for n in names if n not in sys.stdlib_module_names and n not in ("relloc_ros", "__future__")}


def _package_xml() -> tuple[set[str], set[str], str]:
    """exec_depend / depend keys, test_depend keys, and the text of the XML comments."""
    text = (ROOT / "package.xml").read_text()
    root = ET.fromstring(text)
    run = {e.text.strip() for tag in ("exec_depend", "depend") for e in root.iter(tag)}
    test = {e.text.strip() for e in root.iter("test_depend")}
    comments = " ".join(re.findall(r"<!--(.*?)-->", text, flags=re.S))
    return run, test, comments


def _setup_requirements() -> dict[str, list[str]]:
    """``INSTALL_REQUIRES`` and ``EXTRAS`` of setup.py (read, not executed) as {"install": [...], extra: [...]}."""
    tree = ast.parse((ROOT / "setup.py").read_text())
    values = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name):
            if node.targets[0].id in ("INSTALL_REQUIRES", "EXTRAS"):
                values[node.targets[0].id] = ast.literal_eval(node.value)
    return {"install": values["INSTALL_REQUIRES"], **values["EXTRAS"]}


def _constraints() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, sep, version = line.partition("==")
            assert sep and version, f"constraints.txt: {line!r} is not an exact pin"
            pins[_canonical(name)] = version
    return pins


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def test_every_imported_module_is_declared():
    run, _, comments = _package_xml()
    install = {_canonical(re.split(r"[<>=!~ ;\[]", r)[0]) for r in _setup_requirements()["install"]}
    for mod in sorted(_package_imports()):
        if ROS_MODULE.match(mod):
            assert mod in run, f"{mod} is imported: add <exec_depend>{mod}</exec_depend> to package.xml"
            continue
        assert mod in PYTHON_DEPS, f"{mod} is imported: declare it in package.xml and setup.py, then in PYTHON_DEPS"
        key, pip_name = PYTHON_DEPS[mod]
        if key is None:
            assert re.search(rf"\b{pip_name}\b", comments), f"{pip_name}: pip-only, say so in a package.xml comment"
        else:
            assert key in run, f"{mod} is imported: <exec_depend>{key}</exec_depend> missing in package.xml"
        assert _canonical(pip_name) in install, f"{pip_name} missing in setup.py INSTALL_REQUIRES"


def test_every_requirement_is_a_range_with_a_tested_pin_inside_it():
    specifiers = pytest.importorskip("packaging.specifiers")
    requirements = pytest.importorskip("packaging.requirements")
    pins = _constraints()
    for group, reqs in _setup_requirements().items():
        for text in reqs:
            req = requirements.Requirement(text)
            assert not any(s.operator == "==" for s in req.specifier), f"{text}: setup.py holds ranges, pins go in " \
                "constraints.txt"
            name = _canonical(req.name)
            assert name in pins, f"{req.name} ({group}) has no pin in constraints.txt"
            assert specifiers.SpecifierSet(str(req.specifier)).contains(pins[name]), f"{req.name}=={pins[name]} " \
                f"is outside {req.specifier}"


def test_no_pin_without_a_requirement():
    names = {_canonical(requirement_name) for reqs in _setup_requirements().values()
             for requirement_name in (re.split(r"[<>=!~ ;\[]", r)[0] for r in reqs)}
    assert sorted(set(_constraints()) - names) == []


def test_package_xml_names_a_maintainer_and_the_license_file_exists():
    root = ET.fromstring((ROOT / "package.xml").read_text())
    maintainer = root.find("maintainer")
    assert maintainer is not None and maintainer.text.strip() and "@" in maintainer.get("email", "")
    assert root.findtext("license") == "Apache-2.0"
    assert "Apache License" in (ROOT / "LICENSE").read_text()[:200]
