"""Manifolds and Lie groups: symbolic and numeric maps with one argument order."""
from .base import LieGroup, Manifold
from .euclidean import Euclidean
from .lie import SE3, SO3
from .spd import SPD
from .sphere import Sphere

__all__ = ["Manifold", "LieGroup", "Euclidean", "Sphere", "SO3", "SE3", "SPD"]
