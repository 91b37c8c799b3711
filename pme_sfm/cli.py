"""The `pme-sfm` command line. Each subcommand lives in its stage module, which offers
``add_arguments(parser)`` and ``cli(args) -> int``; stage modules import their heavy
libraries (pycolmap, onnxruntime, open3d) inside functions so `--help` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import signal
import sys
import threading
from pathlib import Path

from pme_sfm import __version__
from pme_sfm.errors import InputError, StageError
from pme_sfm.options import jsonable

logger = logging.getLogger("pme_sfm")

# name -> (module, one-line help), in pipeline order.
COMMANDS = {
    "demo": ("pme_sfm.pipeline", "synthesise a scene, run the whole pipeline on it, print the figures"),
    "run": ("pme_sfm.pipeline", "every stage that applies: detect, match, reconstruct, export"),
    "init": ("pme_sfm.scene.init_scene", "a scene folder from videos: cameras.json (size, fps; intrinsics unknown or imported)"),
    "synth": ("pme_sfm.synth.synthesize", "write a synthetic scene folder with ground truth"),
    "convert": ("pme_sfm.datasets.convert", "turn a real dataset (Shelf, Panoptic, ...) into a scene folder"),
    "detect": ("pme_sfm.detect.detect_people", "people, 2D joints and re-ID features from videos or images"),
    "sync": ("pme_sfm.sync.synchronize", "time offsets between unsynchronised cameras -> OUT/sync.json, OUT/synced/"),
    "match": ("pme_sfm.matching.match_people", "match people across cameras (PME) -> identities.jsonl"),
    "reconstruct": ("pme_sfm.reconstruction.reconstruct", "cameras and 3D people with COLMAP"),
    "overlays": ("pme_sfm.export.overlays", "draw each view's people in one colour per identity (a picture to check)"),
    "merge": ("pme_sfm.export.merge_models", "align a scene (e.g. SIFT) model to the people's model and merge them"),
    "models": ("pme_sfm.detect.models", "check the ONNX model files detect can use (found, signature, sha256, sources)"),
    "view": ("pme_sfm.viewer", "a Rerun recording of cameras, views and people over time (OUT/recording.rrd)"),
}


# Commands whose options (each stage's default_conf) can also come from --config FILE.json and --set KEY=VALUE.
CONFIGURABLE = ("run", "init", "convert", "detect", "sync", "match", "reconstruct", "overlays", "merge", "view")


class _HelpFormatter(argparse.HelpFormatter):
    """Shows an option's default unless its help already tells it (or there is none to tell)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if ("default" in text or action.default in (None, False, argparse.SUPPRESS)
                or not action.option_strings):
            return text
        return text + " (default: %(default)s)"


def requested_command(argv: list[str]) -> str | None:
    """The command in ``argv`` (the first word that is not a top-level option), None if there is none."""
    word = next((a for a in argv if not a.startswith("-")), None)
    return word if word in COMMANDS else None


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command; with ``only`` (a command, or "" for none), the other commands are listed
    but their stage modules not imported (a command's start-up then costs its own imports only)."""
    parser = argparse.ArgumentParser(
        prog="pme-sfm",
        description="Cameras and 3D people from several uncalibrated static cameras "
                    "(PME person matching + COLMAP).")
    parser.add_argument("--version", action="version", version=f"pme_sfm {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-vv for debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text,
                           formatter_class=_HelpFormatter)
        if only is not None and name != only:
            continue
        module = importlib.import_module(module_name)
        getattr(module, f"add_{name}_arguments", module.add_arguments)(p)
        if name in CONFIGURABLE:
            add_option_arguments(p, name, getattr(module, "default_conf", None))
        p.set_defaults(_run=getattr(module, f"{name}_cli", getattr(module, "cli", None)))
    return parser


def add_option_arguments(parser: argparse.ArgumentParser, name: str, default_conf: dict | None) -> None:
    """--config and --set for a command, and the flags' defaults (to tell the flags a user typed)."""
    if name == "run":
        parser.add_argument("--set", action="append", metavar="STAGE.KEY=VALUE",
                            help="one option of one stage (detect, sync, intrinsics, match, reconstruct), dotted "
                                 "for nested options, VALUE in JSON or a plain string, e.g. "
                                 "match.geometric.agree_threshold_px=20 (repeatable; wins over --config, "
                                 "the flags above win over it)")
    else:
        if not any(action.dest == "config" for action in parser._actions):
            parser.add_argument("--config", type=Path, default=None,
                                help="JSON file with this command's options (the keys listed below)")
        parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                            help="one option (the keys listed below; dotted for nested options), VALUE in JSON "
                                 "or a plain string (repeatable; wins over --config, the flags above win over it)")
        if default_conf:
            shown = ", ".join(f"{key}={json.dumps(value)}" for key, value in default_conf.items()
                              if jsonable(value))
            parser.epilog = f"options (--set KEY=VALUE, --config FILE.json) and their defaults: {shown}"
    parser.set_defaults(_flag_defaults={action.dest: action.default for action in parser._actions
                                        if action.option_strings and action.default is not argparse.SUPPRESS
                                        and action.dest not in ("help", "config", "set")})


def setup_logging(verbose: int, quiet: bool) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose > 1 else logging.INFO)
    if quiet:
        os.environ["TQDM_DISABLE"] = "1"  # -q: no progress bars either (tqdm >= 4.66 reads it)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname).1s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    if verbose < 2:
        try:
            import pycolmap
            pycolmap.logging.minloglevel = 2  # COLMAP's INFO lines drown ours
        except Exception:  # pycolmap missing or older: nothing to silence
            pass


def _terminated(signum, frame):
    # SIGTERM (kill, a job scheduler) ends the run like Ctrl-C: temporary outputs removed, the
    # mapper's child process ended, instead of Python's default of dying on the spot
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(requested_command(argv) or "").parse_args(argv)  # no command: help or an error, no stage
    setup_logging(args.verbose, args.quiet)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _terminated)
    try:
        return int(args._run(args) or 0)
    except InputError as e:
        logger.error("%s", e)
        return 2
    except FileExistsError as e:
        logger.error("%s", e)
        return 2
    except StageError as e:
        logger.error("%s", e)
        return 1
    except KeyboardInterrupt:
        logger.error("interrupted; no partial outputs were kept")
        return 130
    except OSError as e:  # the environment: no permission, a full disk, a vanished folder
        where = e.filename or "a file"
        logger.error("%s: %s; nothing partial was kept", where, e.strerror or e)
        return 1


if __name__ == "__main__":
    sys.exit(main())
