"""tracker-homing: the pose of a 6-DoF tracker in a frame taught with three points."""

__version__ = "0.1.0"
