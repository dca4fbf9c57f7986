"""What a link shows of the raw bytes it receives, to whoever records them."""

from __future__ import annotations

from typing import Protocol


class RawTap(Protocol):
    """Sees every byte a drone sends, as it arrives, and the link's events; times are the link's
    receive clock (monotonic seconds). Called on the event loop: it must not block."""

    def navdata(self, data: bytes, received_s: float) -> None:
        """A navdata datagram from the drone's address."""

    def video(self, data: bytes, received_s: float) -> None:
        """Bytes read from the video connection."""

    def link_event(self, event: str, received_s: float) -> None:
        """``"video_connected"``: a new video stream starts; ``"navdata_silent"``: navdata stopped
        (the next packet may come from a rebooted drone); ``"camera:front"`` / ``"camera:bottom"``:
        the video that follows is that camera's."""
