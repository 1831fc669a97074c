"""A loader thread one item ahead: while the sweep matches one pair, the next one is read
from disk and resized, so the matcher (a GPU above all) does not wait for OpenCV.

``for item, outcome, waited in Prefetcher(items, load): ...`` yields each item in order with
``load(item)``'s outcome (:class:`Loaded`: its value, or the exception it raised, which the
caller turns into that item's row) and the seconds the caller waited for it. Leaving the loop
early (``break``, an exception) stops the thread: use it as a context manager.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass


@dataclass
class Loaded:
    """What ``load(item)`` gave: ``value``, or ``error`` (any exception it raised)."""

    value: object = None
    error: BaseException | None = None


class Prefetcher:
    """Runs ``load`` on ``items`` in order in a daemon thread, ``depth`` items ahead."""

    def __init__(self, items: Sequence, load: Callable[[object], object], depth: int = 1):
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        self.items, self.load = list(items), load
        self.queue: queue.Queue = queue.Queue(maxsize=depth)
        self.stop = threading.Event()
        self.waited = 0.0  # seconds the consumer waited, in all
        self.thread = threading.Thread(target=self._work, daemon=True, name="xres-loader")

    def _work(self) -> None:
        for item in self.items:
            if self.stop.is_set():
                return
            try:
                outcome = Loaded(value=self.load(item))
            except BaseException as exc:  # noqa: BLE001 - handed to the consumer, as its row
                outcome = Loaded(error=exc)
            while not self.stop.is_set():  # a bounded put, so that close() is never stuck
                try:
                    self.queue.put((item, outcome), timeout=0.05)
                    break
                except queue.Full:
                    continue

    def __enter__(self) -> Prefetcher:
        self.thread.start()
        return self

    def __iter__(self) -> Iterator[tuple[object, Loaded, float]]:
        if not self.thread.is_alive() and not self.thread.ident:
            self.thread.start()
        for _ in self.items:
            start = time.perf_counter()
            item, outcome = self.queue.get()
            waited = time.perf_counter() - start
            self.waited += waited
            yield item, outcome, waited

    def close(self) -> None:
        """Stop the thread (after the item it is loading) and drop what it has loaded."""
        self.stop.set()
        while self.thread.is_alive():
            try:
                self.queue.get_nowait()
            except queue.Empty:
                self.thread.join(timeout=0.05)

    def __exit__(self, *exc) -> None:
        self.close()
