"""What this process has used: CPU seconds and peak memory (report.json's per-step figures, the
benchmarks in tools/). Linux first; elsewhere ``resource``'s figures."""
from __future__ import annotations

import time


def cpu_seconds() -> float:
    """User + system CPU seconds of this process and of its children that have ended (the workers of
    ``processes.process_map``; not the mapper's children, which the forkserver starts)."""
    import resource

    return sum(u.ru_utime + u.ru_stime for u in (resource.getrusage(resource.RUSAGE_SELF),
                                                  resource.getrusage(resource.RUSAGE_CHILDREN)))


def peak_memory_mb() -> float:
    """The largest resident size of this process so far, MB: Linux's VmHWM (ru_maxrss elsewhere,
    which Linux carries over from the parent across fork and exec)."""
    try:
        with open("/proc/self/status") as f:
            return round(next(int(line.split()[1]) for line in f if line.startswith("VmHWM:")) / 1024, 1)
    except (OSError, StopIteration, ValueError, IndexError):
        import resource

        return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


class StepLaps:
    """Per step: seconds, CPU seconds (this process and the mapper's children: on a shared machine
    the steadier figure) and the peak memory so far, for report.json's "timings_s", "cpu_s" and
    "peak_memory_mb"."""

    def __init__(self):
        self.timings: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self.peak_mb: dict[str, float] = {}
        self._tic, self._cpu, self._child_peak_mb = time.perf_counter(), cpu_seconds(), 0.0

    def __call__(self, name: str, children: list[dict] = ()) -> None:
        """``children``: the usage ({"cpu_s", "peak_memory_mb"}) of the step's child processes."""
        now, cpu = time.perf_counter(), cpu_seconds()
        self._child_peak_mb = max([self._child_peak_mb] + [c["peak_memory_mb"] for c in children])
        self.timings[name] = round(now - self._tic, 3)
        self.cpu[name] = round(cpu - self._cpu + sum(c["cpu_s"] for c in children), 3)
        self.peak_mb[name] = max(peak_memory_mb(), self._child_peak_mb)
        self._tic, self._cpu = now, cpu
