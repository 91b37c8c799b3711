#!/usr/bin/env python
"""Run a command and sample its process tree's memory every few seconds: the largest sum of PSS over the tree
(a page the forked workers share counts once), of RSS (shared pages counted per process), and the root process's
RSS; prints them with the wall time and the load average at start and end (the docs' 30,000-frame runs):

    /usr/bin/time -v .venv/bin/python tools/watch_tree.py --log W/mem.log -- .venv/bin/pme-sfm -v run W/scene30000 -o W/run30000

Reading /proc/PID/smaps_rollup of a 2 GB process costs CPU: about 2.5% of a core at the default 2 s
(12% at 0.5 s), which /usr/bin/time counts in.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path


def _children(pid: int) -> list[int]:
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _tree(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += _children(p)
    return out


def _rollup_kb(pid: int) -> dict[str, int]:
    out = {}
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            parts = line.split()
            if parts and parts[0] in ("Rss:", "Pss:"):
                out[parts[0]] = int(parts[1])
    except OSError:
        pass
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--every-s", type=float, default=2.0, help="sampling interval")
    parser.add_argument("--log", type=Path, default=None, help="every sample: seconds, processes, PSS, RSS, root RSS")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="the command (after --)")
    args = parser.parse_args()
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("no command given")
    load0, t0 = os.getloadavg(), time.time()
    proc = subprocess.Popen(command)
    peak = {"pss": 0.0, "rss": 0.0, "root": 0.0, "n": 0, "t": 0.0}
    log = open(args.log, "w") if args.log else None
    try:
        while proc.poll() is None:
            pids = _tree(proc.pid)
            usage = [_rollup_kb(p) for p in pids]
            pss, rss = (sum(u.get(k, 0) for u in usage) / 1024 for k in ("Pss:", "Rss:"))
            root = usage[0].get("Rss:", 0) / 1024
            if log:
                log.write(f"{time.time() - t0:.1f} {len(pids)} {pss:.0f} {rss:.0f} {root:.0f}\n")
                log.flush()
            if pss > peak["pss"]:
                peak.update(pss=pss, n=len(pids), t=time.time() - t0)
            peak["rss"], peak["root"] = max(peak["rss"], rss), max(peak["root"], root)
            time.sleep(args.every_s)
    finally:
        if log:
            log.close()
    print(f"watch_tree: wall {time.time() - t0:.1f} s, max tree PSS {peak['pss']:.0f} MiB (at {peak['t']:.0f} s, "
          f"{peak['n']} processes), max tree RSS {peak['rss']:.0f} MiB, max root RSS {peak['root']:.0f} MiB, "
          f"load average {' '.join(f'{v:.2f}' for v in load0)} -> {' '.join(f'{v:.2f}' for v in os.getloadavg())}",
          file=sys.stderr)
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
