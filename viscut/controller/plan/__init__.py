"""Planning: Cardinal splines, desired knife poses (eq. 12-13), image trajectories (eq. 14-15)."""

from viscut.controller.plan.spline import CardinalSpline, chord_parameter
from viscut.controller.plan.trajectory import (
    ImagePlan,
    PathPrediction,
    Phases,
    Planner,
    PosePlan,
    knife_pose,
    knife_poses,
    min_jerk,
)

__all__ = [
    "CardinalSpline",
    "chord_parameter",
    "ImagePlan",
    "PathPrediction",
    "Phases",
    "Planner",
    "PosePlan",
    "knife_pose",
    "knife_poses",
    "min_jerk",
]
