"""coopload's HTTP service: the allocator over FastAPI (``coopload.http.app.create_app``, ``coopload serve``).

The web layer depends on ``allocator``; ``allocator`` never imports it. Importing
this package is cheap (``coopload`` imports ``coopload.cli.serve`` for every command);
FastAPI loads only when the app is built.
"""


def __getattr__(name):
    if name == "create_app":
        from coopload.http.app import create_app

        return create_app
    raise AttributeError(name)


__all__ = ["create_app"]
