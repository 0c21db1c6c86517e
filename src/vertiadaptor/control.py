"""The control interface every stage shares (docs/design.md section 2).

The simulator drives by these numbers, the dataset stores and cuts at them, the models step by them and
the planner plans within them; they live in the foundation so that none of those needs the simulator
(or MuJoCo) to know them. ``sim.SimConfig`` takes its defaults from here.
"""

from __future__ import annotations

DT_S = 0.1
"""the model step, s: control, logging and prediction at 10 Hz"""
SPEED_RANGE_MPS = (0.0, 3.0)
"""the forward speed a command may ask for (min, max), m/s; commands are clipped to it"""
FLIP_TILT_DEG = 70.0
"""tilt (the angle between the body's z axis and up) past which the robot counts as flipped, degrees"""
EDGE_MARGIN_M = 1.0
"""distance to the world's edge within which the robot counts as out of bounds, m"""
