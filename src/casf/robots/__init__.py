"""Robots in configuration space: kinematic models, points on every link, and their Jacobians."""

from casf.robots.robot import Robot

__all__ = ["Robot"]
