"""pme_sfm.threads: the ordered thread map the pair verification uses."""
import threading
import time

import pytest

from pme_sfm.threads import num_threads, thread_map


def test_thread_map_keeps_order_and_uses_threads():
    seen = set()

    def work(x):
        seen.add(threading.get_ident())
        time.sleep(0.01 * (5 - x % 5))  # later items finish first
        return x * x

    assert thread_map(work, range(20), 3) == [x * x for x in range(20)]
    assert len(seen) > 1
    assert thread_map(work, range(4), 1) == [0, 1, 4, 9]
    assert num_threads(0) >= 1 and num_threads(3) == 3


def test_thread_map_error_stops_the_queued_calls():
    started = []

    def work(x):
        started.append(x)
        if x == 1:
            raise ValueError("bad item 1")
        time.sleep(0.05)
        return x

    with pytest.raises(ValueError, match="bad item 1"):
        thread_map(work, range(200), 2)
    time.sleep(0.2)
    assert len(started) < 20  # the rest were cancelled, not run after the error
