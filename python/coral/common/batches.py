"""Network calls in batches of one fixed size, so that what a network
gives for a row does not depend on the rows played beside it."""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import numpy.typing as npt

#: Rows of every network call made while playing (:func:`in_fixed_batches`).
PLAY_ROWS = 16


def in_fixed_batches(fn: Callable[[npt.NDArray[Any]], npt.ArrayLike], x: npt.NDArray[Any],
                     rows: int = PLAY_ROWS) -> npt.NDArray[np.float32]:
    """``fn`` applied to ``x`` in batches of exactly ``rows`` rows (the last
    one padded with copies of its first row), its outputs for the real rows
    stacked, float32.

    Why: a network's output for a row changes (by about 1e-6) with the
    number of rows in its batch, because the matrix kernels change with it,
    and a closed-loop episode turns that into another trajectory. Batches of
    one fixed size make an episode independent of how many envs play beside
    it (``--envs``, the tail of a list, a resumed evaluation that plays only
    the missing episodes, a one-env ``coral render`` replay); within a batch
    of that size a row's output depends neither on its position nor on its
    neighbours (``tests/test_eval.py`` checks both). CORAL's training is
    unaffected (its rollouts batch their ``n_envs`` rows, its observation
    is the simulator's vector); a camera baseline's VAE encoder goes
    through this in training too, so the latents of the terminal
    observations of the envs that just finished an episode (encoded apart
    from the others) differ from those of commits before this module.
    """
    parts = []
    for lo in range(0, len(x), rows):
        part = x[lo:lo + rows]
        k = len(part)
        if k < rows:
            part = np.concatenate([part, np.repeat(part[:1], rows - k, axis=0)])
        out = np.asarray(fn(part), dtype=np.float32)
        if len(out) != rows:
            raise ValueError(f"a batch of {rows} rows gave {len(out)} outputs")
        parts.append(out[:k])
    return np.concatenate(parts) if parts else np.asarray(fn(x), dtype=np.float32)
