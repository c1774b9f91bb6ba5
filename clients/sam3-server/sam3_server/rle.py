"""The wire's mask format: COCO-style uncompressed RLE, row-major, runs
alternating 0 and 1 and starting with 0 (`cybo.v1.RleMask`)."""

from __future__ import annotations

import numpy as np


def encode(mask: np.ndarray) -> list[int]:
    """Runs of a 2-D boolean mask, row-major, starting with a (maybe empty) run of 0."""
    flat = np.asarray(mask, dtype=bool).reshape(-1)
    if flat.size == 0:
        return [0]
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate(([0], change, [flat.size]))
    runs = np.diff(bounds).tolist()
    if flat[0]:
        runs.insert(0, 0)
    return [int(r) for r in runs]


def decode(counts: list[int], width: int, height: int) -> np.ndarray:
    """The boolean mask of `counts` (height × width); raises ValueError on a bad length."""
    total = int(sum(counts))
    if total != width * height:
        raise ValueError(f"runs add up to {total}, expected {width * height}")
    values = np.zeros(len(counts), dtype=bool)
    values[1::2] = True
    return np.repeat(values, counts).reshape(height, width)
