"""``HotPath``: POST /v1/allocate and /v1/compare straight to the allocation routes' ``answer``."""

from __future__ import annotations

from coopload.http.routes.allocation import HANDLERS, answer


class HotPath:
    """POST /v1/allocate and /v1/compare straight to ``answer``, past FastAPI's routing and
    dependency machinery (``benchmarks/api_latency.py`` measures the difference). The FastAPI
    routes run the same ``answer``; they document the endpoints and are the fallback. Sits inside ``Guard``, so the token and size checks come first."""

    def __init__(self, app, offload: bool = False):
        self.app, self.offload = app, offload

    async def __call__(self, scope, receive, send):
        run = HANDLERS.get(scope["path"]) if scope["type"] == "http" and scope["method"] == "POST" else None
        if run is None:
            return await self.app(scope, receive, send)
        chunks = []
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return
            chunks.append(message.get("body", b""))
            if not message.get("more_body", False):
                break
        status, payload, extra = await answer(scope, b"".join(chunks), run, self.offload)
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(payload)).encode()), *extra]})
        await send({"type": "http.response.body", "body": payload})
