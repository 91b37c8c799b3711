"""Threads for work that releases the GIL (OpenCV's RANSAC, numpy on large arrays): the count an option
asks for, and an ordered map that stops its queued work on an error or Ctrl-C."""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable


def num_threads(option: int | None) -> int:
    """``option`` threads, or this machine's CPU count when it is 0 / None."""
    return int(option or 0) or os.cpu_count() or 1


def thread_map(fn: Callable, items: Iterable, threads: int) -> list:
    """``[fn(x) for x in items]`` on ``threads`` threads, in order. An exception (or KeyboardInterrupt)
    cancels the calls not yet started and is raised at once, after the running ones return."""
    items = list(items)
    if threads <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    pool = ThreadPoolExecutor(max_workers=threads)
    try:
        return list(pool.map(fn, items))
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
