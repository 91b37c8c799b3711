"""The `pme-sfm view` command: its flags, the recording, then serving, spawning or telling how to open it."""
from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from pme_sfm.viewer.conf import default_conf, merge_conf, parse_frames
from pme_sfm.viewer.data import ViewData
from pme_sfm.viewer.layout import blueprint
from pme_sfm.viewer.record import load_and_write
from pme_sfm.viewer.serve import has_display, serve, spawn

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The `pme-sfm view` flags."""
    parser.description = (
        "Write a Rerun recording of a result (OUT/recording.rrd): the registered cameras with their poses, "
        "the views' images and 2D people (with --scene), the 3D people per identity, the scene points and the "
        "run's summary, on a frame timeline. Open the file with `rerun OUT/recording.rrd`, or use --serve "
        "(web viewer on this machine) or --spawn (native viewer). Needs rerun-sdk: pip install -e \".[viewer]\".")
    parser.add_argument("output_dir", type=Path, metavar="OUT", help="output folder of `pme-sfm run` (sparse/0, "
                        "skeletons.jsonl, report.json)")
    parser.add_argument("--scene", type=Path, default=None,
                        help="the scene folder of that run: adds each view's media, detections (coloured by "
                             "identity) and the reprojected 3D skeletons")
    parser.add_argument("--frames", default=None, metavar="FIRST:END",
                        help="record only frames FIRST <= frame < END (e.g. 0:100, 50:) (default: all)")
    parser.add_argument("--save", type=Path, default=None, metavar="FILE.rrd",
                        help="where to write the recording (default: OUT/recording.rrd)")
    show = parser.add_mutually_exclusive_group()
    show.add_argument("--serve", action="store_true",
                      help="then serve it to the web viewer on localhost and print the address (Ctrl-C stops)")
    show.add_argument("--spawn", action="store_true",
                      help="then open it in the native Rerun viewer (needs a display)")
    parser.add_argument("--port", type=int, default=9090, help="web viewer port for --serve")
    parser.add_argument("--grpc-port", type=int, default=9876, help="port of the recording's server for --serve")
    parser.add_argument("--no-media", action="store_true", help="leave out the videos / images (smaller file)")
    parser.add_argument("--media-max-side", type=int, default=default_conf["media_max_side_px"], metavar="PX",
                        help="downscale media to this longer side")
    parser.add_argument("--every", type=int, default=default_conf["media_every"], metavar="N",
                        help="log every N-th media frame")


def view_config(args: argparse.Namespace) -> dict:
    """The options the typed flags set."""
    return {"output": str(args.save) if args.save else None, "frames": parse_frames(args.frames),
            "media": not args.no_media, "media_max_side_px": args.media_max_side, "media_every": args.every}


def cli(args: argparse.Namespace) -> int:
    """`pme-sfm view`: write the recording, then show it as the flags ask."""
    from pme_sfm.options import command_line_options

    path, data = load_and_write(args.output_dir, args.scene, merge_conf(command_line_options(args, view_config)))
    return show(path, args.serve, args.spawn, args.port, args.grpc_port, data)


def show(path: Path, serve_: bool, spawn_: bool, port: int = 9090, grpc_port: int = 9876,
         data: ViewData | None = None) -> int:
    """After writing: serve (blocks until Ctrl-C), spawn, or tell how to open the file."""
    layout = blueprint(data) if data is not None else None
    if serve_:
        address, rec = serve(path, port, grpc_port, layout)
        print(f"web viewer: {address}", flush=True)   # the one line a user needs; logging may be quiet
        logger.info("serving %s; Ctrl-C stops", path)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            rec.disconnect()
            return 0
    if spawn_:
        if has_display():
            spawn(path, layout)
            return 0
        logger.warning("no display for the native viewer (DISPLAY is not set); open the file elsewhere with "
                       "`rerun %s`, or use --serve", path)
        return 0
    logger.info("open it with: rerun %s", path)
    return 0
