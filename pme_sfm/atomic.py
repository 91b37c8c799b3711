"""Outputs that appear only complete: write to a temporary sibling, then rename into place.

An interrupted run leaves at most a hidden ``.tmp-*`` sibling, never a half-written output.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_dir(path: str | Path, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary folder that replaces ``path`` when the block ends without error."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists (use --overwrite to replace it)")
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{path.name}-", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; outputs get the user's usual mode
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _replace(tmp, path)


def _replace(src: Path, target: Path) -> None:
    """Move ``src`` to ``target``, replacing a file or a whole folder there."""
    if target.is_dir() and not target.is_symlink():
        old = target.with_name(f".old-{target.name}-{os.getpid()}")
        os.replace(target, old)
        os.replace(src, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(src, target)


@contextlib.contextmanager
def staged_outputs(out_dir: str | Path, overwrite: bool = True,
                   last: tuple[str, ...] = ("report.json",)) -> Iterator[Path]:
    """Yield a temporary folder; when the block succeeds, move each of its entries into
    ``out_dir`` (replacing entries of the same name), the ``last`` names at the end.

    Unlike ``atomic_dir`` the other files of ``out_dir`` stay: stages of one run share OUT/
    (matching writes identities.jsonl, reconstruction sparse/ and skeletons.jsonl). Each entry
    appears complete, and the marker written last (report.json) appears only when all did.
    """
    out_dir = Path(out_dir)
    with atomic_dir(out_dir.parent / f".stage-{out_dir.name}-{os.getpid()}") as tmp:
        yield tmp
        out_dir.mkdir(parents=True, exist_ok=True)
        entries = sorted(tmp.iterdir(), key=lambda p: (p.name in last, p.name))
        clashes = [p.name for p in entries if (out_dir / p.name).exists()]
        if clashes and not overwrite:
            raise FileExistsError(f"{out_dir} already holds {clashes} (use --overwrite to replace)")
        for entry in entries:
            _replace(entry, out_dir / entry.name)
    shutil.rmtree(out_dir.parent / f".stage-{out_dir.name}-{os.getpid()}", ignore_errors=True)


@contextlib.contextmanager
def atomic_file(path: str | Path, mode: str = "w") -> Iterator:
    """Yield an open file whose content replaces ``path`` only once fully written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".tmp-{path.name}-", dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600
        with os.fdopen(fd, mode) as f:
            yield f
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_json(path: str | Path, obj, indent: int | None = 1) -> Path:
    with atomic_file(path) as f:
        json.dump(obj, f, indent=indent)
    return Path(path)


def write_jsonl(path: str | Path, rows) -> Path:
    with atomic_file(path) as f:
        for row in rows:
            f.write(json.dumps(row, separators=(",", ":")) + "\n")
    return Path(path)
