"""Random draws reserved now and handed out later, piece by piece (pure numpy, no I/O).

The synthesis takes some large blocks from one random stream in one piece (each camera's track noise,
the feature jitter of all its detections). Holding such a block for 30,000 frames is most of the memory.
``ReservedDraws`` moves the stream past a block exactly as drawing it would (it draws the block in pieces and
drops them), keeps the stream's state at the block's start, and draws the block again from that
state, in order, as the caller needs its rows. numpy's ``Generator`` fills an array element by element from
its bit stream, so the rows are the same numbers whatever the pieces: the same seed gives the same scene.
"""
from __future__ import annotations

import numpy as np

_PIECE_ELEMENTS = 1 << 20   # elements drawn at a time while moving the stream past a block


def _generator_in(state: dict) -> np.random.Generator:
    """A generator in a saved bit-generator ``state``."""
    bits = getattr(np.random, state["bit_generator"])()
    bits.state = state
    return np.random.Generator(bits)


class ReservedDraws:
    """``rows`` rows of shape ``row_shape`` from ``getattr(rng, method)``, reserved from ``rng`` now."""

    def __init__(self, rng: np.random.Generator, method: str, row_shape: tuple, rows: int):
        self._start = rng.bit_generator.state
        self._rows = int(rows)
        self._method = method
        self._row_shape = tuple(row_shape)
        self.restart()
        step = max(1, _PIECE_ELEMENTS // max(int(np.prod(self._row_shape)), 1))
        for start in range(0, self._left, step):
            getattr(rng, method)((min(step, self._left - start),) + self._row_shape)

    def restart(self) -> None:
        """Hand the block out again from its first row."""
        self._copy = _generator_in(self._start)
        self._left = self._rows

    @property
    def rows_left(self) -> int:
        return self._left

    def take(self, n: int) -> np.ndarray:
        """The next ``n`` rows of the block [n x row_shape]."""
        if n > self._left:
            raise ValueError(f"ReservedDraws: {n} rows asked, {self._left} left")
        self._left -= n
        return getattr(self._copy, self._method)((n,) + self._row_shape)
