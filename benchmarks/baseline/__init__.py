"""A frozen copy of the allocator's hot path as it was before the performance
work (allocator/core.py, limits.py, compensation.py, grasp.py at the first
commit, plus the lead's later semantic fixes, e.g. stage 2 over y alone), kept as the straightforward reference: tests/test_hotpath.py checks
that the optimised Allocator returns the same numbers, and the solver
benchmark can report the speed-up against it. Never optimise this copy."""

from .core import Allocator as BaselineAllocator

__all__ = ["BaselineAllocator"]
