"""coopload's HTTP service: the allocator over FastAPI (``create_app``, ``coopload serve``).

The web layer depends on ``allocator``; ``allocator`` never imports it.
"""

from .app import create_app

__all__ = ["create_app"]
