"""Progress bars (tqdm) that ``pme-sfm -q`` silences: the CLI sets ``TQDM_DISABLE`` for quiet runs, and a
stage's own ``progress`` option can turn its bars off too."""
from __future__ import annotations

import os


def bar(iterable=None, enabled: bool = True, **kwargs):
    """``tqdm(iterable, **kwargs)``, disabled when ``enabled`` is false or TQDM_DISABLE is set."""
    from tqdm import tqdm

    disabled = not enabled or os.environ.get("TQDM_DISABLE", "").lower() in ("1", "true", "yes")
    return tqdm(iterable, disable=disabled, **kwargs)
