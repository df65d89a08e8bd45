"""Robots as data: URDF parsing, batched FK, meshes, keypoint sets and part groups."""

from ctrnetx.robot.model import KeypointSet, Robot
from ctrnetx.robot.spec import builtin_robots, load_robot, robot_from_spec

__all__ = ["KeypointSet", "Robot", "builtin_robots", "load_robot", "robot_from_spec"]
