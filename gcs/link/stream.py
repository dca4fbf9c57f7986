"""Fan-out of a link's messages to any number of asyncio consumers, each with its own buffer."""

from __future__ import annotations

import asyncio
import collections
from collections.abc import AsyncIterator
from typing import Generic, TypeVar

T = TypeVar("T")


class _Subscriber(Generic[T]):
    def __init__(self, capacity: int) -> None:
        self.items: collections.deque[T] = collections.deque(maxlen=capacity)
        self.ready = asyncio.Event()
        self.dropped = 0


class Broadcast(Generic[T]):
    """Publish once, every subscriber receives; a slow subscriber never holds up the others.

    Each subscriber has a bounded buffer of ``capacity`` items. When it is full the oldest item
    is dropped and counted: with ``capacity=1`` this is *latest wins* (video frames); a large
    capacity keeps every item of a consumer that keeps up (IMU samples) and still bounds memory
    when one does not. Publish and subscribe from the event loop's thread.
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self._capacity = capacity
        self._subscribers: set[_Subscriber[T]] = set()
        self._closed = False

    @property
    def dropped(self) -> int:
        """Items dropped so far across the current subscribers."""
        return sum(s.dropped for s in self._subscribers)

    @property
    def subscribers(self) -> int:
        return len(self._subscribers)

    @property
    def backlog(self) -> int:
        """Items published and not yet taken by the slowest subscriber."""
        return max((len(s.items) for s in self._subscribers), default=0)

    def publish(self, item: T) -> None:
        for sub in self._subscribers:
            if len(sub.items) == self._capacity:
                sub.dropped += 1
            sub.items.append(item)
            sub.ready.set()

    def close(self) -> None:
        """End every subscription once its buffer is drained."""
        self._closed = True
        for sub in self._subscribers:
            sub.ready.set()

    async def subscribe(self) -> AsyncIterator[T]:
        """Yield items published from now on, until :meth:`close`."""
        sub: _Subscriber[T] = _Subscriber(self._capacity)
        self._subscribers.add(sub)
        try:
            while True:
                while sub.items:
                    yield sub.items.popleft()
                if self._closed:
                    return
                sub.ready.clear()
                await sub.ready.wait()
        finally:
            self._subscribers.discard(sub)
