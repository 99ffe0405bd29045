"""Start states of a batch drawn from several generators, one segment of rows each.

A vectorised env's ``reset`` takes either one generator for the whole batch or a list of
``(generator, count)`` segments. The segments let one batch hold episodes that were seeded apart:
an ES worker steps the mean's evaluation episodes in the same batch as a chunk of perturbations,
and each keeps the starts it would have had in a batch of its own.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

Starts = (
    np.random.Generator
    | Sequence[tuple[np.random.Generator, int] | tuple[np.random.Generator, int, int, int]]
)


def _rows(drawn, a: int, b: int):
    return tuple(x[a:b] for x in drawn) if isinstance(drawn, tuple) else drawn[a:b]


def draw_starts(sample: Callable, rng: Starts, n: int):
    """``sample(rng, n)`` for one generator; for segments, each segment's ``sample(g, count)``
    in turn, concatenated row-wise (tuples of arrays element by element). A segment
    ``(g, count, first, total)`` takes rows ``first`` to ``first + count`` of ``sample(g,
    total)``: a share of a batch of episodes whose other rows another batch plays (a worker's
    share of the mean's evaluation), with the starts it has in the whole (a sampler may draw
    every row's first coordinate before any second one).

    Raises:
        ValueError: the segments' counts do not add up to ``n``, or a share lies outside its
            whole.
    """
    if isinstance(rng, np.random.Generator):
        return sample(rng, n)
    counts = [int(seg[1]) for seg in rng]
    if sum(counts) != n or any(k < 1 for k in counts):
        raise ValueError(f"start segments of {counts} rows for a batch of {n}")
    parts = []
    for g, count, *share in rng:
        if not share:
            parts.append(sample(g, count))
            continue
        first, total = share
        if not 0 <= first <= first + count <= total:
            raise ValueError(f"a share of rows {first} to {first + count} of {total}")
        parts.append(_rows(sample(g, total), first, first + count))
    if isinstance(parts[0], tuple):
        return tuple(np.concatenate(p) for p in zip(*parts, strict=True))
    return np.concatenate(parts)
