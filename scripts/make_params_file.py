"""Write config/estimator.yaml from the estimator node's parameter specs (every parameter, its default).

Usage (from the repository root): ``python scripts/make_params_file.py`` (``--check``: exit 1 if the file
is out of date). ``test/package/test_params_file.py`` checks the file against the node.
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from relloc_ros.ros.params import ESTIMATOR_PARAMS  # noqa: E402

OUT = ROOT / "config" / "estimator.yaml"
HEADER = "".join(line + "\n" for line in (
    "# Parameters of the estimator node (node name relloc_estimator) with their defaults.",
    "#   ros2 run relloc_ros estimator --ros-args --params-file config/estimator.yaml",
    "#   ros2 run relloc_ros estimator --ros-args -r __ns:=/pair1 \\",
    "#     --params-file $(ros2 pkg prefix relloc_ros)/share/relloc_ros/config/estimator.yaml",
    '# "/**/relloc_estimator" matches the node in any namespace. Types matter: a float parameter needs a decimal',
    "# point (-20.0, not -20). A value the node refuses (docs/ros.md) stops it at start with the reason.",
    '# Parameters marked "run time" can also be changed with `ros2 param set`; the others are read-only.',
    "# Written by scripts/make_params_file.py from the node's parameter specs.",
    "/**/relloc_estimator:",
    "  ros__parameters:",
))


def _value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return json.dumps(v)


def render() -> str:
    """The file's text."""
    lines = [HEADER]
    for spec in ESTIMATOR_PARAMS:
        text = spec.description + ("" if spec.read_only else " [run time]")
        wrapped = textwrap.wrap(text, 110)
        lines.append("".join(f"    # {'' if i == 0 else '  '}{w}\n" for i, w in enumerate(wrapped)))
        lines.append(f"    {spec.name}: {_value(spec.default)}\n")
    return "".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="only check that the file is up to date")
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        return 0 if OUT.read_text() == text else 1
    OUT.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
