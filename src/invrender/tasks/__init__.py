"""Tasks built on the renderer and the solver: pose estimation (pose.py) and its command line (pose_cli.py),
and the end-to-end demo (demo.py)."""

from .pose import JACOBIANS, PoseResult, estimate_pose, pose_errors, render_pose

__all__ = ["JACOBIANS", "PoseResult", "estimate_pose", "pose_errors", "render_pose"]
