"""The model behind a micro-batching worker thread, so that concurrent requests share forward passes.

Requests put one range image each on a queue and await a future. The worker takes the first waiting
image, then collects more until ``max_batch`` images or ``max_wait_s`` have passed, runs one
``LoadedModel.encode`` on the stacked batch and resolves every future from the event loop's thread.
The forward pass never runs on the event loop.
"""

from __future__ import annotations

import asyncio
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

_STOP = object()


class EncodesRangeImages(Protocol):
    """What the encoder needs of ``model.checkpoint.LoadedModel``."""

    def encode(self, range_images: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass
class _Job:
    image: np.ndarray
    future: asyncio.Future[tuple[np.ndarray, np.ndarray]]
    loop: asyncio.AbstractEventLoop


class BatchEncoder:
    """Args:
        model: anything with ``encode(range_images[B, H, W]) -> (descriptors[B, D], features[B, C, W])``.
        max_batch: most images per forward pass.
        max_wait_s: how long the first image of a batch waits for company.
        on_batch: called with each batch size (metrics).
        threads: torch intra-op threads for the worker (0 leaves torch's default).
    """

    def __init__(self, model: EncodesRangeImages, max_batch: int, max_wait_s: float,
                 on_batch: Callable[[int], None] | None = None, threads: int = 0) -> None:
        self.model = model
        self.max_batch = max_batch
        self.max_wait_s = max_wait_s
        self._on_batch = on_batch
        self._threads = threads
        self._queue: queue.Queue[Any] = queue.Queue()
        self._thread: threading.Thread | None = None

    @property
    def queue_depth(self) -> int:
        return self._queue.qsize()

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="cctnet-encoder", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        if self._thread is not None:
            self._queue.put(_STOP)
            self._thread.join()
            self._thread = None

    async def encode(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One (H, W) range image -> (descriptor (D,), column features (C, W))."""
        if self._thread is None:
            raise RuntimeError("the encoder is not running")
        loop = asyncio.get_running_loop()
        future: asyncio.Future[tuple[np.ndarray, np.ndarray]] = loop.create_future()
        self._queue.put(_Job(np.asarray(image, dtype=np.float32), future, loop))
        return await future

    async def encode_many(self, images: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
        return list(await asyncio.gather(*(self.encode(img) for img in images)))

    # ------------------------------------------------------------------ worker thread
    def _run(self) -> None:
        if self._threads > 0:
            import torch

            torch.set_num_threads(self._threads)
        while True:
            first = self._queue.get()
            if first is _STOP:
                return
            batch = [first]
            deadline = time.monotonic() + self.max_wait_s
            stop_after = False
            while len(batch) < self.max_batch:
                remaining = deadline - time.monotonic()
                try:
                    item = self._queue.get(timeout=remaining) if remaining > 0 else self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is _STOP:
                    stop_after = True
                    break
                batch.append(item)
            self._process(batch)
            if stop_after:
                return

    def _process(self, batch: list[_Job]) -> None:
        # Jobs of different shapes cannot share a forward pass; group them.
        groups: dict[tuple[int, ...], list[_Job]] = {}
        for job in batch:
            groups.setdefault(job.image.shape, []).append(job)
        for jobs in groups.values():
            if self._on_batch is not None:
                self._on_batch(len(jobs))
            try:
                desc, feat = self.model.encode(np.stack([j.image for j in jobs]))
                results: list[Any] = [(np.asarray(desc[i]), np.asarray(feat[i])) for i in range(len(jobs))]
                failed = False
            except Exception as exc:  # noqa: BLE001 - handed to the awaiting requests, not swallowed
                results = [exc] * len(jobs)
                failed = True
            for job, result in zip(jobs, results, strict=True):
                job.loop.call_soon_threadsafe(_resolve, job.future, result, failed)


def _resolve(future: asyncio.Future[Any], result: Any, failed: bool) -> None:
    if future.cancelled():
        return
    if failed:
        future.set_exception(result)
    else:
        future.set_result(result)
