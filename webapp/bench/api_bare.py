"""The API bench's baseline: a bare FastAPI app answering `GET /api/state` with a fixed JSON
document (one `sopra serve` just answered), served by uvicorn as `sopra serve` serves its API.

`python -m webapp.bench.api_bare PORT` reads the document from stdin, prints `ready` once
uvicorn listens and serves until stdin closes or SIGTERM. The route returns the parsed
document as a dict, as a minimal FastAPI app would (FastAPI encodes it on every request).
"""

from __future__ import annotations

import asyncio
import json
import sys
from typing import Any

import uvicorn
from fastapi import FastAPI


def bare_app(document: dict[str, Any]) -> FastAPI:
    app = FastAPI()

    @app.get("/api/state")
    async def state() -> dict[str, Any]:
        return document

    return app


async def _serve(port: int, document: dict[str, Any]) -> None:
    config = uvicorn.Config(bare_app(document), host="127.0.0.1", port=port, log_level="warning")
    server = uvicorn.Server(config)
    task = asyncio.create_task(server.serve())
    while not server.started and not task.done():
        await asyncio.sleep(0.05)
    print("ready", flush=True)
    await asyncio.to_thread(sys.stdin.read)  # until the bench closes our stdin
    server.should_exit = True
    await task


def main() -> None:
    port = int(sys.argv[1])
    document = json.loads(sys.stdin.readline())
    asyncio.run(_serve(port, document))


if __name__ == "__main__":
    main()
