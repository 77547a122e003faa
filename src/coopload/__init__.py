"""coopload: optimisation-based load distribution for cooperative manipulation."""

__version__ = "0.1.0"
