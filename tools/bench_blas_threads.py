#!/usr/bin/env python
"""Matching with one BLAS thread against BLAS threads as they come: alternating runs of
``match_scene`` on one loaded scene; prints the medians (docs/scale.md).

    .venv/bin/python tools/bench_blas_threads.py SCENE [--repeats 3]

The limit is switched off by replacing ``threadpoolctl.threadpool_limits`` with a no-op for the
"as they come" runs; the identities of both settings are compared too.
"""
from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time

import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scene")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    import threadpoolctl

    from pme_sfm.matching import match_people
    from pme_sfm.scene import load_scene

    scene, conf = load_scene(args.scene), match_people.merge_conf({})
    real = threadpoolctl.threadpool_limits
    settings = {"one BLAS thread": real, "BLAS threads as they come": lambda *a, **k: contextlib.nullcontext()}
    times = {name: [] for name in settings}
    ids = {}
    try:
        for _ in range(args.repeats):
            for name, limits in settings.items():
                threadpoolctl.threadpool_limits = limits
                t0 = time.perf_counter()
                ids[name], _ = match_people.match_scene(scene, conf, progress=False)
                times[name].append(time.perf_counter() - t0)
    finally:
        threadpoolctl.threadpool_limits = real
    a, b = ids.values()
    same = a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    print("| setting | median s | runs s |\n|---|---|---|")
    for name, t in times.items():
        print(f"| {name} | {statistics.median(t):.1f} | {', '.join(f'{x:.1f}' for x in t)} |")
    print(f"\nidentities identical: {same}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
