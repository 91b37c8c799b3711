"""Worker processes for pure-Python / small-numpy work that the GIL keeps on one core (per-camera tracking,
per-frame clustering): an ordered map over forked children that see the parent's data without copying it.

The children are forked, not spawned: they inherit the caller's arrays (a long recording's scene is
gigabytes) copy-on-write, so only chunk bounds go to them and only their results come back. ``fn`` and the
items may therefore be anything, closures included; the results must pickle. An error in a child is raised
in the parent, as is a child that dies; on an error or Ctrl-C (which the children ignore: the parent
handles it) the chunks not yet started are cancelled and the children are ended at once.
"""
from __future__ import annotations

import gc
import multiprocessing as mp
import signal
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Iterable, Sequence

from pme_sfm.errors import StageError
from pme_sfm.progress import bar
from pme_sfm.threads import num_threads

_POLL_S = 0.1

# what the forked children run: set by process_map while it forks them, read by _run_chunk
_WORK: tuple[Callable, Sequence] | None = None


def num_processes(option: int | None) -> int:
    """``option`` processes, or this machine's CPU count when it is 0 / None (as ``threads.num_threads``)."""
    return num_threads(option)


def _ignore_sigint() -> None:
    # Ctrl-C reaches the whole process group: the parent alone handles it (it ends the workers); a worker
    # interrupted inside the pool's queues could leave them locked and the parent waiting for ever
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run_chunk(bounds: tuple[int, int]) -> list:
    fn, items = _WORK
    return [fn(items[i]) for i in range(*bounds)]


def _result(future):
    """The future's result, waited for in short steps: Ctrl-C may be delivered to another thread of this
    process, and the main thread only sees it when it wakes."""
    while True:
        try:
            return future.result(timeout=_POLL_S)
        except TimeoutError:
            continue


def chunk_bounds(n: int, chunks: int) -> list[tuple[int, int]]:
    """``chunks`` contiguous (start, stop) ranges covering range(n), sizes differing by at most one."""
    chunks = max(1, min(chunks, n))
    edges = [n * i // chunks for i in range(chunks + 1)]
    return [(a, b) for a, b in zip(edges, edges[1:])]


def process_map(fn: Callable, items: Iterable, processes: int, chunks_per_process: int = 8,
                min_items: int = 2, progress: bool = False, **bar_kwargs) -> list:
    """``[fn(x) for x in items]`` in ``processes`` forked children, in order; in this process when
    ``processes`` <= 1 or there are fewer than ``min_items`` items (forking and ending the children
    costs about 0.2 s with a scene of a few hundred MB: short work is faster here). The items are cut
    into ``processes x chunks_per_process`` contiguous chunks (a few per child, so that an uneven chunk
    does not leave a core idle at the end). ``progress``: a progress bar (``bar_kwargs``: its desc,
    unit), per chunk."""
    global _WORK
    items = items if isinstance(items, Sequence) else list(items)
    if processes <= 1 or len(items) < max(min_items, 2):
        return [fn(x) for x in bar(items, progress, **bar_kwargs)]
    if _WORK is not None:
        raise RuntimeError("process_map called from inside process_map's own work")
    processes = min(processes, len(items))
    _WORK = (fn, items)
    before = set(mp.active_children())
    # the parent's objects moved out of the collector's reach while the children fork: a collection in a
    # child would otherwise write to every container's header and so copy every page holding one
    gc.freeze()
    pool = ProcessPoolExecutor(processes, mp_context=mp.get_context("fork"), initializer=_ignore_sigint)
    workers, futures, finished = [], [], False
    try:
        # forked at the first submit, all at once (the fork context starts every worker then)
        futures = [pool.submit(_run_chunk, b) for b in chunk_bounds(len(items), processes * chunks_per_process)]
        workers = [p for p in mp.active_children() if p not in before]
        _WORK = None  # the children have their copy; the parent keeps no reference to the work
        gc.unfreeze()
        out = []
        with bar(total=len(items), enabled=progress, **bar_kwargs) as shown:
            for future in futures:
                part = _result(future)
                out += part
                shown.update(len(part))
        finished = True
        return out
    except BrokenProcessPool as e:
        raise StageError(f"a worker process died ({e}; out of memory?)") from None
    finally:
        _WORK = None
        gc.unfreeze()
        if not finished:
            # an error or Ctrl-C: the queued chunks cancelled and the running ones ended now, not awaited
            for future in futures:
                future.cancel()
            for worker in workers:
                worker.kill()
        pool.shutdown(wait=True, cancel_futures=True)
