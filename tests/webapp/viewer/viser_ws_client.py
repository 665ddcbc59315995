"""A test that acts as a browser: viser's websocket protocol with the `websockets` client.

Server → client frames are viser's hybrid format ([8 B raw size][8 B zstd size][zstd
msgpack {"messages": [...]}][binary buffers]); numpy arrays stay placeholders here, which is
all the tests need (types, names, small fields). Client → server messages are plain msgpack
of `Message.as_serializable_dict()` (viser._messages is private: the package pins viser).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from typing import Any

import msgspec
import numpy as np
import viser
import viser._messages as vm
import websockets
import zstandard

SUBPROTOCOL = f"viser-v{viser.__version__}"
Msg = dict[str, Any]


def decode_frame(data: bytes) -> list[Msg]:
    """The messages of one server → client websocket frame."""
    raw_size = int.from_bytes(data[:8], "little")
    zstd_size = int.from_bytes(data[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(
        data[16 : 16 + zstd_size], max_output_size=raw_size
    )
    return list(msgspec.msgpack.decode(inner)["messages"])


def is_position(name: str, p: np.ndarray, tol_m: float = 1e-4) -> Callable[[Msg], bool]:
    """A `wait_for` predicate: node `name` moved to within `tol_m` [m] of `p`."""

    def pred(m: Msg) -> bool:
        return (
            m["type"] == "SetPositionMessage"
            and m["name"] == name
            and float(np.linalg.norm(np.array(m["position"]) - p)) < tol_m
        )

    return pred


def is_gui_value(uuid: str, value: object) -> Callable[[Msg], bool]:
    """A `wait_for` predicate: widget `uuid` was set to `value` (compared with `is`)."""

    def pred(m: Msg) -> bool:
        return (
            m["type"] == "GuiUpdateMessage"
            and m["uuid"] == uuid
            and m["updates"].get("value") is value
        )

    return pred


class BrowserClient:
    """One connected fake browser; every message received is kept with its arrival time, and
    every websocket frame's arrival time (viser sends one window of messages per frame)."""

    def __init__(self, port: int) -> None:
        self.url = f"ws://127.0.0.1:{port}"
        self.received: list[tuple[float, Msg]] = []
        self.frames: list[float] = []
        self._ws: Any = None
        self._reader: asyncio.Task[None] | None = None
        self._new = asyncio.Event()

    async def __aenter__(self) -> BrowserClient:
        self._ws = await websockets.connect(
            self.url, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=5
        )
        self._reader = asyncio.create_task(self._read())
        # A client counts as connected only after its first camera message.
        await self.send(
            vm.ViewerCameraMessage(
                wxyz=(1.0, 0.0, 0.0, 0.0),
                position=(0.5, -0.4, 0.0),
                fov=1.0,
                near=0.01,
                far=100.0,
                image_height=480,
                image_width=640,
                look_at=(0.0, 0.0, -0.25),
                up_direction=(0.0, 0.0, 1.0),
            )
        )
        return self

    async def __aexit__(self, *_exc: object) -> None:
        if self._reader is not None:
            self._reader.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._reader
        await self._ws.close()

    async def _read(self) -> None:
        async for data in self._ws:
            now = time.monotonic()
            self.frames.append(now)
            for msg in decode_frame(data):
                self.received.append((now, msg))
            self._new.set()

    async def send(self, msg: vm.Message) -> None:
        await self._ws.send(msgspec.msgpack.encode(msg.as_serializable_dict()))

    async def wait_for(
        self, pred: Callable[[Msg], bool], timeout_s: float = 5.0, after_s: float = 0.0
    ) -> Msg:
        """The first message received at or after monotonic `after_s` satisfying `pred`."""
        deadline = time.monotonic() + timeout_s
        while True:
            for t, msg in self.received:
                if t >= after_s and pred(msg):
                    return msg
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                kinds = sorted({m["type"] for _, m in self.received})
                raise AssertionError(f"no matching message in {timeout_s} s; got types {kinds}")
            self._new.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._new.wait(), remaining)

    # --- finding widgets and nodes as a browser would ------------------------------------
    async def gui_uuid(self, label: str) -> str:
        msg = await self.wait_for(
            lambda m: (
                m["type"].startswith("Gui")
                and isinstance(m.get("props"), dict)
                and m["props"].get("label") == label
            )
        )
        return str(msg["uuid"])

    async def node_name(self, message_type: str) -> str:
        msg = await self.wait_for(lambda m: m["type"] == message_type)
        return str(msg["name"])

    async def click(self, label: str) -> None:
        await self.send(vm.GuiUpdateMessage(await self.gui_uuid(label), {"value": True}))

    async def drag(self, name: str, positions: list[tuple[float, float, float]]) -> None:
        """Drag the gizmo `name` through `positions` (start, updates, end)."""
        await self.send(vm.TransformControlsDragStartMessage(name=name))
        for p in positions:
            await self.send(
                vm.TransformControlsUpdateMessage(name=name, wxyz=(1.0, 0.0, 0.0, 0.0), position=p)
            )
            await asyncio.sleep(0.03)
        await self.send(vm.TransformControlsDragEndMessage(name=name))
