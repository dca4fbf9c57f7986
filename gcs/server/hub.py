"""Fan-out of video and telemetry to the browsers, latest wins per client.

A slow viewer never stalls the pipeline or the other viewers: each client has a one-item slot
that a newer item overwrites, and its own sender task. A viewer that stops reading altogether is
dropped once one send has waited ``STALL_S`` (its socket's buffers full). JPEGs are encoded on the
pipeline thread, once per distinct set of overlay layers among the clients (most share the default).
"""

from __future__ import annotations

import asyncio
import collections
import itertools
import logging
import math
import time
from collections.abc import Callable

import cv2

from gcs.config import OverlayConfig
from gcs.messages import Snapshot
from gcs.vision.overlay import draw_overlay

log = logging.getLogger(__name__)

JPEG_QUALITY = 80
LATENCY_WINDOW = 600  # sends over which the latency median is taken
# A send that waits this long (the viewer's socket full: it stopped reading) drops the viewer. A
# slow viewer's sends go out within a frame time or two, latest wins; a stalled one would keep its
# task, socket and buffered frame for as long as its peer keeps the connection open.
STALL_S = 3.0


class Client:
    """One connected browser: a latest-wins slot and, for video, the layers it wants."""

    _ids = itertools.count(1)

    def __init__(self, layers: frozenset[str] = frozenset()) -> None:
        self.id = next(self._ids)
        self.layers = layers
        self._item: object | None = None
        self._ready = asyncio.Event()
        self.sent = 0
        self.replaced = 0  # items overwritten before they were sent: this client is slow

    @property
    def pending(self) -> bool:
        """Whether an item waits in the slot."""
        return self._item is not None

    def put(self, item: object) -> None:
        if self._item is not None:
            self.replaced += 1
        self._item = item
        self._ready.set()

    async def get(self) -> object:
        await self._ready.wait()
        self._ready.clear()
        item, self._item = self._item, None
        return item


class Hub:
    """Keeps the clients and feeds them.

    Args:
        loop: the event loop the WebSockets live on (snapshots arrive on another thread).
        overlay: the overlay options (and default layers).
        clock: monotonic seconds, the clock of ``Frame.received_s``.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, overlay: OverlayConfig,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._loop = loop
        self._overlay = overlay
        self._clock = clock
        self.video_clients: set[Client] = set()
        self.telemetry_clients: set[Client] = set()
        self._latencies_ms: collections.deque[float] = collections.deque(maxlen=LATENCY_WINDOW)
        self.jpegs_encoded = 0

    # ---------------------------------------------------------------------------------------
    # Pipeline thread

    def on_snapshot(self, snapshot: Snapshot) -> None:
        """Encode one JPEG per layer set in use and hand them to the loop."""
        wanted = {client.layers for client in list(self.video_clients)}
        if not wanted:
            return
        jpegs = {}
        for layers in wanted:
            image = draw_overlay(snapshot.frame.image, snapshot.flow, snapshot.laser, self._overlay, layers)
            ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            if ok:
                jpegs[layers] = data.tobytes()
        self.jpegs_encoded += len(jpegs)
        self._loop.call_soon_threadsafe(self._deliver, jpegs, snapshot.frame.received_s)

    def _deliver(self, jpegs: dict[frozenset[str], bytes], received_s: float) -> None:
        for client in self.video_clients:
            data = jpegs.get(client.layers)
            if data is not None:
                client.put((data, received_s))

    # ---------------------------------------------------------------------------------------
    # Event loop

    def publish_telemetry(self, message: str) -> None:
        for client in self.telemetry_clients:
            client.put(message)

    def record_sent(self, received_s: float) -> None:
        """A JPEG of the frame received at ``received_s`` has just left the server."""
        if received_s > 0:
            self._latencies_ms.append((self._clock() - received_s) * 1000.0)

    def clients(self) -> dict[str, int]:
        """How many viewers of each kind are connected, and how many slots hold an item."""
        everyone = [*self.video_clients, *self.telemetry_clients]
        return {"video": len(self.video_clients), "telemetry": len(self.telemetry_clients),
                "pending": sum(client.pending for client in everyone)}

    def latency_ms_median(self) -> float:
        values = sorted(self._latencies_ms)
        return values[len(values) // 2] if values else math.nan
