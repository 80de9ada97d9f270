"""Decode frames ahead of the consumer in a background thread (PNG decoding, undistortion
and resizing release the GIL in OpenCV, so this overlaps with tracking)."""
from __future__ import annotations

import queue
import threading
from typing import Any, Iterable, Iterator

_END = object()


class Prefetcher:
    """Iterate ``source`` (a dataset or any iterable) with up to ``depth`` items decoded ahead.

    One pass, in order. An exception raised while producing item k is re-raised in the
    consumer when it asks for item k (items before it are delivered first), with the worker's
    traceback. :meth:`close` (or leaving the ``with`` block, or dropping out of a ``for``
    loop over it) stops the worker promptly: it never blocks longer than ``poll_s`` on the
    full queue before noticing. ``depth=0`` runs everything in the caller's thread.
    """

    def __init__(self, source: Iterable[Any], depth: int = 4, *, poll_s: float = 0.05) -> None:
        if isinstance(depth, bool) or not isinstance(depth, int) or depth < 0:
            raise ValueError(f"prefetch depth must be an integer >= 0, got {depth!r}")
        self.source = source
        self.depth = depth
        self._poll_s = poll_s
        self._stop = threading.Event()
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        self._started = False
        if depth > 0:
            self._queue = queue.Queue(maxsize=depth)
            self._thread = threading.Thread(target=self._work, name="gassidy-prefetch", daemon=True)
            self._thread.start()

    def __len__(self) -> int:
        return len(self.source)  # type: ignore[arg-type]

    def _items(self) -> Iterator[Any]:
        # a dataset iterates by index and applies its own policy (e.g. skip_bad_frames)
        yield from self.source

    def _put(self, item: Any) -> bool:
        assert self._queue is not None
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=self._poll_s)
                return True
            except queue.Full:
                continue
        return False

    def _work(self) -> None:
        try:
            for item in self._items():
                if self._stop.is_set() or not self._put(("item", item)):
                    return
            self._put(("end", None))
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer
            self._put(("error", exc))

    def __iter__(self) -> Iterator[Any]:
        if self._started:
            raise RuntimeError("a Prefetcher can be iterated once")
        self._started = True
        if self._thread is None:
            yield from self._items()
            return
        assert self._queue is not None
        try:
            while True:
                try:
                    kind, payload = self._queue.get(timeout=self._poll_s)
                except queue.Empty:
                    if not self._thread.is_alive() and self._queue.empty():
                        return  # stopped by close()
                    continue
                if kind == "item":
                    yield payload
                elif kind == "error":
                    raise payload
                else:
                    return
        finally:
            self.close()

    def close(self, timeout: float = 5.0) -> None:
        """Stop the worker and wait (up to ``timeout`` s) for it to end."""
        self._stop.set()
        if self._thread is None:
            return
        if self._queue is not None:  # free a worker blocked on a full queue right away
            try:
                while True:
                    self._queue.get_nowait()
            except queue.Empty:
                pass
        if self._thread is not threading.current_thread():
            self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        """Whether the worker thread is still running."""
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> "Prefetcher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
