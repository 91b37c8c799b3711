"""What this process has used: CPU seconds and peak memory (report.json's per-step figures, the
benchmarks in tools/). Linux first; elsewhere ``resource``'s figures."""
from __future__ import annotations


def cpu_seconds() -> float:
    """User + system CPU seconds of this process."""
    import resource

    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def peak_memory_mb() -> float:
    """The largest resident size of this process so far, MB: Linux's VmHWM (ru_maxrss elsewhere,
    which Linux carries over from the parent across fork and exec)."""
    try:
        with open("/proc/self/status") as f:
            return round(next(int(line.split()[1]) for line in f if line.startswith("VmHWM:")) / 1024, 1)
    except (OSError, StopIteration, ValueError, IndexError):
        import resource

        return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
