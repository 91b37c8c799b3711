"""Showing a recording: the web viewer served on this machine, or the native viewer spawned."""
from __future__ import annotations

import os
import sys
from pathlib import Path

from pme_sfm.errors import StageError
from pme_sfm.viewer.conf import require_rerun


def has_display() -> bool:
    """Whether a native window can open here."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def serve(path: str | Path, web_port: int = 9090, grpc_port: int = 9876, blueprint_=None):
    """Serve a recording to the web viewer on this machine; returns (web viewer address, recording stream).
    The servers run as long as the process and the returned stream do."""
    from urllib.parse import quote

    rr = require_rerun()
    from rerun.chunk import RrdReader

    rec = rr.RecordingStream("pme_sfm")
    try:
        sink = rr.GrpcServerSink(bind_ip="127.0.0.1", port=int(grpc_port))
        rec.set_sinks(sink, default_blueprint=blueprint_)
        # Rerun's SDK has no bind address for the web viewer's HTTP server (it serves only the viewer's
        # files); the recording itself is served on 127.0.0.1 only.
        rr.serve_web_viewer(web_port=int(web_port), open_browser=False, connect_to=sink.uri)
    except RuntimeError as e:  # a port in use
        rec.disconnect()
        raise StageError(f"--serve: {e}; pick free ports with --port / --grpc-port ({path} is written)") from None
    rec.send_chunks(RrdReader(str(path)).stream())
    rec.flush()
    return f"http://localhost:{int(web_port)}/?url={quote(sink.uri, safe='')}", rec


def spawn(path: str | Path, blueprint_=None) -> None:
    """Open the recording in the native Rerun viewer (a separate process)."""
    rr = require_rerun()
    from rerun.chunk import RrdReader

    import shutil

    # the `rerun` command of rerun-sdk sits beside this Python (PATH may not hold the venv's bin/)
    beside = Path(sys.executable).parent / "rerun"
    exe = shutil.which("rerun") or (str(beside) if beside.is_file() else None)
    rec = rr.RecordingStream("pme_sfm")
    rr.spawn(executable_path=exe, default_blueprint=blueprint_, recording=rec)
    rec.send_chunks(RrdReader(str(path)).stream())
    rec.flush()
    rec.disconnect()
