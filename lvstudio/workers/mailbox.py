"""The worker's outbox: the engine never waits, a slow consumer sees only the latest steps.

The engine thread :meth:`Mailbox.put` s every message and goes on computing. A sender thread
:meth:`Mailbox.take` s them one at a time, and only when the consumer has *credit*: the consumer
acknowledges each message it reads, and at most ``window`` messages are unacknowledged at any
time. While the consumer is busy, messages wait here, and a new ``Step`` of a view replaces the
pending older one of the same key (the older one is handed to ``on_drop`` and counted), so the
backlog is bounded by the number of views plus the non-step messages, and what the consumer
reads next is the newest state. Stage results, warnings, errors and the result are never
dropped. The order of what is delivered is the order of :meth:`put`.

After :meth:`close` (the run has ended) the rest is delivered without waiting for credit, so a
worker can always finish sending and exit.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Hashable
from typing import Any


class Mailbox:
    """A credit-limited, step-coalescing FIFO between two threads.

    Parameters
    ----------
    window : messages the consumer may have unacknowledged (``>= 1``).
    on_drop : called with each item dropped in favour of a newer one of the same key, and with
        each item :meth:`drop_all` removes.
    """

    def __init__(self, window: int = 2, on_drop: Callable[[Any], None] | None = None):
        if window < 1:
            raise ValueError(f"window = {window}, expected >= 1")
        self._cond = threading.Condition()
        self._items: list[tuple[Hashable | None, Any]] = []
        self._credit = window
        self._closed = False
        self._on_drop = on_drop
        self.dropped = 0

    def put(self, item: Any, key: Hashable | None = None) -> None:
        """Queue ``item``; a non-``None`` ``key`` replaces a pending item with the same key."""
        with self._cond:
            if key is not None:
                for i, (k, old) in enumerate(self._items):
                    if k == key:
                        del self._items[i]
                        self.dropped += 1
                        if self._on_drop is not None:
                            self._on_drop(old)
                        break
            self._items.append((key, item))
            self._cond.notify_all()

    def add_credit(self, n: int = 1) -> None:
        """The consumer has read ``n`` more messages."""
        with self._cond:
            self._credit += n
            self._cond.notify_all()

    def close(self) -> None:
        """No more puts; deliver what is left without waiting for credit."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def take(self, timeout: float | None = None) -> Any | None:
        """The next item once there is one and credit for it (or the box is closed).

        Returns ``None`` when the box is closed and empty, or after ``timeout`` seconds.
        """
        with self._cond:
            ready = self._cond.wait_for(
                lambda: (
                    (self._items and (self._credit > 0 or self._closed))
                    or (self._closed and not self._items)
                ),
                timeout,
            )
            if not ready or not self._items:
                return None
            self._credit -= 1
            return self._items.pop(0)[1]

    def drop_all(self) -> int:
        """Remove every pending item (passing each to ``on_drop``); how many."""
        with self._cond:
            items, self._items = self._items, []
            self._cond.notify_all()
        if self._on_drop is not None:
            for _, item in items:
                self._on_drop(item)
        return len(items)

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)
