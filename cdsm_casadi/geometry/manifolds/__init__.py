"""Manifolds and Lie groups: symbolic and numeric maps with one argument order.

Layer 1 (geometry): the maps only. What the DS's closest-point projection needs of a manifold
beyond them is the DS layer's own protocol, met by adapters in :mod:`cdsm_casadi.symbolic.projection`.
"""
from .base import LieGroup, Manifold
from .euclidean import Euclidean
from .lie import SE3, SO3
from .spd import SPD
from .sphere import Sphere

__all__ = ["Manifold", "LieGroup", "Euclidean", "Sphere", "SO3", "SE3", "SPD"]
