"""coopload allocator: load distribution for K arms rigidly holding one object.

Pure math: imports neither coopload/sim/ nor api/. See ``Allocator`` for the hot path
and ``allocate`` (coopload.service.allocate) for the request/response API.
"""

from coopload.core.allocator import Allocation, Allocator, ArmConfig
from coopload.core.grasp import grasp_matrix, skew, weighted_inverse

__all__ = ["Allocator", "ArmConfig", "Allocation", "grasp_matrix", "skew", "weighted_inverse"]
