"""Background-thread batch prefetcher, so the accelerator never waits on numpy or JPEG decoding.

Batches are produced in step order by one thread (image decoding fans out to the sampler's
worker pool) and handed over through a bounded queue; an optional `transform` (e.g. the device
transfer) also runs on that thread. Errors raised while producing a batch re-raise in the consumer.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator

_DONE = object()


class Prefetcher:
    """Iterate `(step, make_batch(step))` for step in [start, stop), `depth` batches ahead."""

    def __init__(self, make_batch: Callable[[int], object], start: int, stop: int, depth: int = 2,
                 transform: Callable[[object], object] | None = None):
        self._make = make_batch
        self._transform = transform or (lambda b: b)
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(start, stop), daemon=True,
                                        name="actjax-prefetch")
        self._thread.start()

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self, start: int, stop: int) -> None:
        try:
            for step in range(start, stop):
                if self._stop.is_set() or not self._put((step, self._transform(self._make(step)))):
                    return
        except BaseException as e:  # hand the error to the consumer thread
            self._put(e)
            return
        self._put(_DONE)

    def __iter__(self) -> Iterator[tuple[int, object]]:
        while True:
            item = self._queue.get()
            if item is _DONE:
                return
            if isinstance(item, BaseException):
                raise item
            yield item

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
