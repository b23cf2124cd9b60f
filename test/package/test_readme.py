"""The README's Python example runs as printed and gives a confident pose within its covariance."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from scipy.stats import chi2

from relloc_ros.core.so3 import so3_log

README = Path(__file__).resolve().parents[2] / "README.md"


def _example() -> str:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    found = [b for b in blocks if "from relloc_ros import" in b]
    assert len(found) == 1, "the README has one Python example importing from relloc_ros"
    return found[0]


def test_readme_example_runs_and_its_pose_is_within_its_covariance(capsys):
    namespace: dict[str, object] = {}
    exec(compile(_example(), str(README), "exec"), namespace)  # noqa: S102 - our own README
    result, scenario = namespace["result"], namespace["scenario"]
    assert result.status == "ok" and result.confident
    truth = scenario.pose
    e = np.concatenate([truth.t_m - result.pose.t_m, so3_log(truth.R @ result.pose.R.T)])  # ROS order, left
    assert float(e @ np.linalg.solve(result.cov_ros, e)) < chi2.ppf(0.999, 6)
    assert "ok" in capsys.readouterr().out
