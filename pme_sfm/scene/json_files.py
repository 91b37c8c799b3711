"""Reading the scene's JSON and JSON-lines files with one-line errors that name the file."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np


from pme_sfm.errors import InputError


MAX_FRAME_INDEX = 10**9            # frame numbers in file names and identities.jsonl


def _unique_keys(pairs):
    out = dict(pairs)
    if len(out) != len(pairs):
        keys = [k for k, _ in pairs]
        dup = sorted({k for k in keys if keys.count(k) > 1})
        raise InputError(f"duplicate key(s) {dup} in one object")
    return out


_JSON_NUMBER_TYPES = {int, float}


def _finite_floats(values: list) -> np.ndarray | None:
    """A JSON list of numbers as float [N] (``real_number`` of each element, at C speed), or None
    when an element is not a finite number: a bool, string, null, list, NaN or an integer beyond
    float range."""
    if not set(map(type, values)) <= _JSON_NUMBER_TYPES:
        return None
    try:
        arr = np.array(values, dtype=float)
    except OverflowError:
        return None
    return arr if np.isfinite(arr).all() else None


def load_json(path: Path, what: str | None = None):
    """Parsed JSON of ``path``; InputError naming the file (and ``what`` it should be) when it
    is missing, unreadable, malformed, nested absurdly deep or repeats a key within an object
    (JSON allows it, but the last value would silently win)."""
    expected = f" (expected {what})" if what else ""
    if not path.is_file():
        raise InputError(f"{path}: file not found{expected}")
    try:
        return json.loads(path.read_text(), object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: malformed JSON ({e}){expected}") from None
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not a text file ({e}){expected}") from None
    except RecursionError:
        raise InputError(f"{path}: JSON nested too deeply{expected}") from None
    except InputError as e:
        raise InputError(f"{path}: {e}{expected}") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror}){expected}") from None


def _read_lines(path: Path) -> list[str]:
    try:
        return path.read_text().splitlines()
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None
