"""Ray-query backends behind one interface (non-differentiable "which triangle, at which distance")."""

from .base import RayAccel, make_accel

__all__ = ["RayAccel", "make_accel"]
