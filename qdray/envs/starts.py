"""Start states of a batch drawn from several generators, one segment of rows each.

A vectorised env's ``reset`` takes either one generator for the whole batch or a list of
``(generator, count)`` segments. The segments let one batch hold episodes that were seeded apart:
an ES worker steps the mean's evaluation episodes in the same batch as a chunk of perturbations,
and each keeps the starts it would have had in a batch of its own.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

Starts = np.random.Generator | Sequence[tuple[np.random.Generator, int]]


def draw_starts(sample: Callable, rng: Starts, n: int):
    """``sample(rng, n)`` for one generator; for segments, each segment's ``sample(g, count)``
    in turn, concatenated row-wise (tuples of arrays element by element).

    Raises:
        ValueError: the segments' counts do not add up to ``n``.
    """
    if isinstance(rng, np.random.Generator):
        return sample(rng, n)
    counts = [int(k) for _, k in rng]
    if sum(counts) != n or any(k < 1 for k in counts):
        raise ValueError(f"start segments of {counts} rows for a batch of {n}")
    parts = [sample(g, k) for g, k in rng]
    if isinstance(parts[0], tuple):
        return tuple(np.concatenate(p) for p in zip(*parts, strict=True))
    return np.concatenate(parts)
