"""Defaults that the command line shows and the heavy modules use, kept free of numpy so
that ``beaconloc <command> --help`` loads none of the estimation code."""

from __future__ import annotations

import math

STRATEGY_NAMES = ("none", "paper", "full")
"""The filter's strategies (``server.core.localizer.STRATEGIES``; a test keeps them equal)."""

DEFAULT_START_SIGMA_XY_M = 0.1
DEFAULT_START_SIGMA_THETA_RAD = math.radians(5.0)
"""Spread of a known start (``evaluate(start_pose=...)``): 0.1 m and 5 deg."""
