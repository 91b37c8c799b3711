"""Long native calls (COLMAP's mappers) in a child process, so that Ctrl-C and a time limit end them.

pycolmap's C++ code holds the interpreter while it runs: a SIGINT waits until it returns (minutes,
or never on degenerate input). Run in a child, the call is ended the moment the parent is
interrupted or the time limit passes, and the parent cleans up as on any other error.
"""
from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import signal
import sys
import time
import types
from typing import Any, Callable

from pme_sfm.errors import StageError

logger = logging.getLogger(__name__)
_POLL_S = 0.1


class ChildTimeout(StageError):
    """The call did not finish within its time limit (the child was ended)."""


# what the children run, loaded once in the server: each child then starts in 0.02 s, not 0.12 s
_PRELOAD = ["pme_sfm", "pycolmap", "pme_sfm.reconstruction.mapping"]


def _context():
    # forkserver: children fork from a clean server that has pycolmap loaded, not from a parent
    # that may hold OpenCV / onnxruntime threads (fork) and without re-importing everything (spawn)
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(_PRELOAD)
    return ctx


def prestart() -> None:
    """Start the server that children fork from now, so that its imports (about 0.5 s) overlap the
    work before the first ``call`` instead of delaying it. Idempotent."""
    from multiprocessing import forkserver

    _context()
    with _without_main_module():
        forkserver.ensure_running()


@contextlib.contextmanager
def _without_main_module():
    """The child needs nothing from the parent's ``__main__`` (the called function lives in
    pme_sfm); without this, multiprocessing imports the user's script again in the child, and a
    script with no ``if __name__ == "__main__"`` guard would run again there."""
    main = sys.modules.get("__main__")
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        sys.modules["__main__"] = main


def _child_main(conn, fn: Callable, args: tuple) -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # Ctrl-C reaches the child too: let it end at once
    try:
        conn.send(("ok", fn(*args)))
    except BaseException as e:  # report any failure to the parent, which raises it there
        conn.send(("error", f"{type(e).__name__}: {e}"))
    finally:
        conn.close()


def call(fn: Callable, args: tuple = (), timeout_s: float | None = None, what: str = "the call") -> Any:
    """``fn(*args)`` run in a child process; its (picklable) result.

    KeyboardInterrupt in the parent kills the child and re-raises; past ``timeout_s`` the child is
    killed and ``ChildTimeout`` raised; an exception in the child becomes a ``StageError`` naming
    ``what``, as does a child that dies (e.g. a C++ abort).
    """
    ctx = _context()
    parent_conn, child_conn = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child_main, args=(child_conn, fn, args), daemon=True)
    start = time.monotonic()
    with _without_main_module():
        proc.start()
    child_conn.close()
    try:
        while True:
            if parent_conn.poll(_POLL_S):
                try:
                    status, value = parent_conn.recv()
                except EOFError:
                    proc.join()
                    _raise_if_interrupted(proc.exitcode)
                    raise StageError(f"{what} ended without a result (exit code {proc.exitcode})") from None
                if status == "error":
                    raise StageError(f"{what} failed: {value}")
                return value
            if not proc.is_alive():
                if parent_conn.poll(0):  # the result came in between the poll above and the child's exit
                    continue
                _raise_if_interrupted(proc.exitcode)
                raise StageError(f"{what} died (exit code {proc.exitcode}; a negative code is the signal)")
            if timeout_s is not None and time.monotonic() - start > timeout_s:
                raise ChildTimeout(f"{what} did not finish within {timeout_s:g} s and was stopped")
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join()
        parent_conn.close()


def _raise_if_interrupted(exitcode: int | None) -> None:
    """A child ended by SIGINT or SIGTERM was interrupted with the run (Ctrl-C reaches the whole process
    group, and the child may die before the parent's own KeyboardInterrupt is raised): the parent stops
    as interrupted, not as a failed call."""
    if exitcode in (-signal.SIGINT, -signal.SIGTERM):
        raise KeyboardInterrupt
