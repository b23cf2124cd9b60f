"""``python -m relloc_ros.experiments``: the paper's figures (:mod:`relloc_ros.experiments.figures`)."""

import sys

from relloc_ros.experiments.figures import main

sys.exit(main())
