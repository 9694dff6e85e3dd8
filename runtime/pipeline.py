"""Two threads of the frame pipeline: a producer run ahead on a worker thread (:func:`prefetched`)
and the sinks fed from their own thread (:class:`SinkThread`), each through a bounded queue, so
posing, splatting and encoding overlap (onnxruntime, numba and PyAV release the GIL) while memory
stays flat: at most ``depth`` items wait between two stages. Items pass by reference, never copied.

Order and errors are those of the sequential loop: items come out in order, an exception raised
by the producer comes out where its item would have, and the sinks get every frame handed to them
before an error, then ``abort()``.
"""
from __future__ import annotations

import queue
import threading
import time
from typing import Callable, Iterable, Iterator

_POLL = 0.05  # seconds between checks of the other side's state while a queue is full or empty
_DONE = object()


def at_once(pool, calls: list) -> list:
    """``[call() for call in calls]``, run at once: the first on this thread, the others on
    ``pool``'s threads (they overlap where the work releases the GIL: numba ``nogil`` kernels,
    onnxruntime). Returns or raises only after every call has ended, since the calls may be
    writing into the caller's arrays."""
    futures = [pool.submit(call) for call in calls[1:]]
    try:
        first = calls[0]()
    finally:
        rest = [f.result() for f in futures]
    return [first] + rest


def _put(q: queue.Queue, item, stop: threading.Event) -> bool:
    """Put ``item`` unless ``stop`` is set first; False when it was not put."""
    while not stop.is_set():
        try:
            q.put(item, timeout=_POLL)
            return True
        except queue.Full:
            pass
    return False


def prefetched(items: Iterable, depth: int = 1) -> Iterator:
    """The items of ``items``, computed on a worker thread up to ``depth`` ahead of the consumer.

    Closing the returned generator (or dropping it) stops the worker after its current item.
    """
    q: queue.Queue = queue.Queue(maxsize=max(1, int(depth)))
    stop = threading.Event()

    def work():
        try:
            for item in items:
                if not _put(q, (item, None), stop):
                    return
        except BaseException as e:  # handed to the consumer, raised there in order
            _put(q, (_DONE, e), stop)
            return
        _put(q, (_DONE, None), stop)

    worker = threading.Thread(target=work, name="dwg-prefetch", daemon=True)

    def consume():
        worker.start()
        try:
            while True:
                item, err = q.get()
                if err is not None:
                    raise err
                if item is _DONE:
                    return
                yield item
        finally:
            stop.set()
            worker.join()

    return consume()


class SinkThread:
    """Feeds ``sinks`` (``write(rgb)``, ``close()``, ``abort()``) from a thread of their own.

    :meth:`put` queues a frame (blocking while ``depth`` frames wait) and raises the sinks' error
    if one happened; :meth:`finish` waits for the queued frames, closes the sinks and raises their
    error; :meth:`abandon` (after an error elsewhere) lets the queued frames reach the sinks, then
    stops the thread without closing them. ``encode`` is the seconds spent in write and close.
    """

    def __init__(self, sinks: list, depth: int = 2, on_frame: Callable[[int], None] | None = None):
        self.sinks = sinks
        self.on_frame = on_frame
        self.encode = 0.0
        self.written = 0
        self.error: BaseException | None = None
        self._q: queue.Queue = queue.Queue(maxsize=max(1, int(depth)))
        self._failed = threading.Event()
        self._thread = threading.Thread(target=self._run, name="dwg-sinks", daemon=True)
        self._thread.start()

    def _run(self):
        try:
            while True:
                rgb = self._q.get()
                if rgb is _DONE or rgb is None:
                    if rgb is _DONE:
                        t = time.perf_counter()
                        for s in self.sinks:
                            s.close()
                        self.encode += time.perf_counter() - t
                    return
                t = time.perf_counter()
                for s in self.sinks:
                    s.write(rgb)
                self.encode += time.perf_counter() - t
                if self.on_frame is not None:
                    self.on_frame(self.written)
                self.written += 1
        except BaseException as e:
            self.error = e
            self._failed.set()

    def _raise(self):
        if self.error is not None:
            raise self.error

    def put(self, rgb) -> None:
        if not _put(self._q, rgb, self._failed):
            self._raise()

    def finish(self) -> None:
        _put(self._q, _DONE, self._failed)
        self._thread.join()
        self._raise()

    def abandon(self) -> None:
        _put(self._q, None, self._failed)
        self._thread.join()
