"""Outputs that appear only complete, and only where they may go.

Every output is written to a temporary folder or file, then renamed into place, so an interrupted
run leaves at most a hidden temporary entry named after its process (``.tmp-<name>-<pid>-*``),
which the next run writing the same output removes once that process is gone.

The rules for output folders (``check_output_dir``):
- an output folder never is, contains or lies inside an input of the same command;
- an existing folder is written into or replaced only when it holds ``MARKER`` (this project wrote
  it) or is empty; ``overwrite`` is needed to replace outputs that exist.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Iterable, Iterator

from pme_sfm.errors import InputError

MARKER = ".pme_sfm_output"  # in every folder this project writes; its presence allows replacing it
_TEMP_PREFIXES = (".tmp", ".old", ".stage")  # .stage-<name>-<pid>: what versions before 0.2 left


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True  # someone else's process, or not a pid we can judge: leave its files alone
    return True


def remove_stale_temporaries(parent: Path, name: str) -> list[Path]:
    """Remove ``parent/.tmp-<name>-<pid>-*`` (and ``.old-``, ``.stage-``) entries of processes that are gone:
    what a killed run of this output left. Entries of running processes are kept."""
    if not parent.is_dir():
        return []
    pattern = re.compile(rf"^(?:{'|'.join(re.escape(p) for p in _TEMP_PREFIXES)})-{re.escape(name)}-(\d+)(?:-.*)?$")
    removed = []
    try:
        entries = list(parent.iterdir())
    except OSError:
        return []
    for entry in entries:
        m = pattern.match(entry.name)
        if m is None or _pid_alive(int(m.group(1))):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                entry.unlink()
        removed.append(entry)
    return removed


def _is_within(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def check_output_dir(out_dir: str | Path, inputs: Iterable[str | Path] = (), replace: bool = True) -> None:
    """InputError when ``out_dir`` may not be written: it is, lies inside or (when the whole folder
    is ``replace``d) contains one of ``inputs``, or it exists, is not empty and was not written by
    this project (no ``MARKER``)."""
    out = Path(out_dir)
    resolved = out.resolve()
    for item in inputs:
        if item is None:
            continue
        src = Path(item).resolve()
        if _is_within(resolved, src):
            raise InputError(f"{out}: the output folder is {'the input' if resolved == src else 'inside the input'} "
                             f"{item}; choose an output folder outside the inputs")
        if replace and _is_within(src, resolved):
            raise InputError(f"{out}: the output folder holds the input {item}, which writing it would "
                             "replace; choose another output folder")
    if out.is_symlink():
        raise InputError(f"{out}: is a symbolic link (to {os.readlink(out)}); give the folder itself, which is "
                         "never replaced through a link")
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder; choose another output folder")
    if out.is_dir() and not (out / MARKER).is_file():
        try:
            empty = next(out.iterdir(), None) is None
        except OSError as e:
            raise InputError(f"{out}: cannot read the output folder ({e.strerror})") from None
        if not empty:
            raise InputError(f"{out}: exists, is not empty and was not written by pme_sfm (no {MARKER}); "
                             "it is left untouched: choose a new or empty output folder")


def claim_output_dir(out_dir: str | Path, inputs: Iterable[str | Path] = ()) -> Path:
    """Make ``out_dir`` (checked as ``check_output_dir``) and mark it as this project's, for steps
    that write sub-folders of OUT themselves (the intrinsics views)."""
    out_dir = Path(out_dir)
    check_output_dir(out_dir, inputs, replace=False)
    out_dir.mkdir(parents=True, exist_ok=True)
    if not (out_dir / MARKER).is_file():
        _write_marker(out_dir)
    return out_dir


def _write_marker(folder: Path) -> None:
    from pme_sfm import __version__

    (folder / MARKER).write_text(json.dumps({"written_by": "pme_sfm", "version": __version__}) + "\n")


@contextlib.contextmanager
def atomic_dir(path: str | Path, overwrite: bool = True, inputs: Iterable[str | Path] = ()) -> Iterator[Path]:
    """Yield a temporary folder that replaces ``path`` when the block ends without error.

    ``path`` is replaced only if this project wrote it (``check_output_dir``) and ``overwrite``.
    """
    path = Path(path)
    check_output_dir(path, inputs, replace=True)
    if path.exists() and not overwrite and any(path.iterdir()):
        raise FileExistsError(f"{path} exists (use --overwrite to replace it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent, path.name)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{path.name}-{os.getpid()}-", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; outputs get the user's usual mode
    try:
        _write_marker(tmp)
        yield tmp
        _replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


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
def staged_outputs(out_dir: str | Path, overwrite: bool = True, last: tuple[str, ...] = ("report.json",),
                   inputs: Iterable[str | Path] = (), expected: Iterable[str] = ()) -> Iterator[Path]:
    """Yield a temporary folder inside ``out_dir``; when the block succeeds, move each of its
    entries into ``out_dir`` (replacing entries of the same name), the ``last`` names at the end.

    Unlike ``atomic_dir`` the other files of ``out_dir`` stay: stages of one run share OUT/
    (matching writes identities.jsonl, reconstruction sparse/ and skeletons.jsonl). Each entry
    appears complete, and the marker written last (report.json) appears only when all did.
    Existing entries are replaced only with ``overwrite``: the ``expected`` names are checked
    before the work starts, every written entry again at the end.
    """
    out_dir = Path(out_dir)
    created = not out_dir.exists()
    claim_output_dir(out_dir, inputs)  # an existing folder it may claim is empty or pme_sfm's already
    clashes = [n for n in expected if (out_dir / n).exists()]
    if clashes and not overwrite:
        raise FileExistsError(f"{out_dir} already holds {clashes} (use --overwrite to replace)")
    remove_stale_temporaries(out_dir, "stage")
    remove_stale_temporaries(out_dir.parent, out_dir.name)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-stage-{os.getpid()}-", dir=out_dir))
    os.chmod(tmp, 0o777 & ~_umask())
    try:
        try:
            yield tmp
        except BaseException:
            if created:  # a folder this call made and nothing landed in: it goes too
                shutil.rmtree(out_dir, ignore_errors=True)
            raise
        entries = sorted(tmp.iterdir(), key=lambda p: (p.name in last, p.name))
        entries = [e for e in entries if e.name != MARKER]
        clashes = [p.name for p in entries if (out_dir / p.name).exists()]
        if clashes and not overwrite:
            raise FileExistsError(f"{out_dir} already holds {clashes} (use --overwrite to replace)")
        for entry in entries:
            _replace(entry, out_dir / entry.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def atomic_file(path: str | Path, mode: str = "w") -> Iterator:
    """Yield an open file whose content replaces ``path`` only once fully written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent, path.name)
    fd, tmp = tempfile.mkstemp(prefix=f".tmp-{path.name}-{os.getpid()}-", dir=path.parent)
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


def disk_full_hint(path: str | Path) -> str:
    """" (the disk holding PATH is full: N kB free)" when it nearly is, else "": for failures whose
    library does not say why (OpenCV's imwrite, COLMAP's database factory)."""
    try:
        free = shutil.disk_usage(Path(path)).free
    except OSError:
        return ""
    return f" (the disk holding {path} is full: {free // 1024} kB free)" if free < 16 * 2**20 else ""


def write_colmap_model(model, folder: str | Path, text: bool = False) -> Path:
    """Write a pycolmap Reconstruction to ``folder`` (binary, or text) and read it back: pycolmap
    leaves truncated files without a word when the disk is full, so a model that does not read
    back with the same images and points is an OSError naming the folder."""
    import errno

    import pycolmap

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    try:
        (model.write_text if text else model.write_binary)(str(folder))
        back = pycolmap.Reconstruction(str(folder))
    except (RuntimeError, ValueError) as e:
        raise OSError(errno.EIO, f"the COLMAP model could not be written ({e}); is the disk full?", str(folder)) from None
    if (back.num_images(), back.num_points3D(), back.num_cameras()) != \
            (model.num_images(), model.num_points3D(), model.num_cameras()):
        raise OSError(errno.ENOSPC, "the COLMAP model was written incomplete; is the disk full?", str(folder))
    return folder
