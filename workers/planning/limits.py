"""The planning problem's fixed sizes and ranges, shared by the models and the planners.

A rope is N_NODES = 16 nodes (N_EDGES = 15 graspable edges); one motion moves the grasped edge's
midpoint by at most MAX_DISPLACEMENT m and turns it by at most MAX_ROTATION rad; the estimator
searches the damping kd and bending stiffness kb within KD_RANGE and KB_RANGE. Its own module so
that `model` and `fastsearch` both import it and neither imports the other at load.
"""

from __future__ import annotations

import math

N_NODES = 16
N_EDGES = N_NODES - 1
KD_RANGE = (1.0, 30.0)
KB_RANGE = (0.05, 1.5)
MAX_DISPLACEMENT = 0.10
MAX_ROTATION = math.pi / 4
