"""Size and writing time of `pme-sfm view` recordings.

Prints a markdown table: scene, frames, cameras, media images, size in MB and seconds to write
(the median of --repeat runs of ``pme_sfm.viewer.main``: reading OUT and the scene, decoding and
encoding the media, logging, writing the .rrd).

    .venv/bin/python tools/bench_viewer.py --case shelf /tmp/v/shelf /tmp/v/shelf_out \
        --case pose2sim /tmp/v/p2s /tmp/v/p2s_out
"""
from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from pme_sfm import viewer  # noqa: E402

logger = logging.getLogger("bench_viewer")


def bench(scene: Path, out: Path, repeat: int, config: dict) -> dict:
    from rerun.chunk import RrdReader

    seconds = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "recording.rrd"
        for _ in range(repeat):
            t0 = time.perf_counter()
            viewer.main(out, scene, {**config, "output": str(path), "progress": False})
            seconds.append(time.perf_counter() - t0)
        size_mb = path.stat().st_size / 1e6
        frames, cameras, images = set(), set(), 0
        for chunk in RrdReader(str(path)).stream().to_chunks():
            entity = chunk.entity_path
            if "frame" in chunk.timeline_names:
                frames |= set(chunk.to_record_batch().column("frame").to_pylist())
            parts = entity.split("/")
            if len(parts) >= 4 and parts[1:3] == ["world", "cameras"]:
                cameras.add(parts[3])
                if entity.endswith("/image"):
                    images += chunk.num_rows
    return {"frames": len(frames), "cameras": len(cameras), "images": images, "size_mb": size_mb,
            "seconds": float(np.median(seconds))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--case", nargs=3, action="append", required=True, metavar=("NAME", "SCENE", "OUT"),
                   help="a scene folder and the output of `pme-sfm run` on it")
    p.add_argument("--repeat", type=int, default=3, help="runs per case; the median is reported")
    p.add_argument("--no-media", action="store_true", help="leave the videos / images out")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    config = {"media": not args.no_media}
    print("| scene | frames | cameras | media images | size MB | seconds (median of %d) |" % args.repeat)
    print("|---|---|---|---|---|---|")
    for name, scene, out in args.case:
        r = bench(Path(scene), Path(out), args.repeat, config)
        print(f"| {name} | {r['frames']} | {r['cameras']} | {r['images']} | {r['size_mb']:.1f} | {r['seconds']:.2f} |",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
