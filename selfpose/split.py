"""Seeded train/test split of pseudo-labelled frames (2/3 : 1/3 by default)."""

from __future__ import annotations

import numpy as np


def split_frames(
    keys: list[tuple[str, int]], train_fraction: float = 2 / 3, seed: int = 0
) -> tuple[list[tuple[str, int]], list[tuple[str, int]]]:
    """Split (scene_id, frame_id) keys into (train, test), seeded and independent of input order.

    The keys are sorted first, then permuted with ``seed``; ``round(n * train_fraction)``
    go to train. Both outputs are sorted. Raises ValueError for a fraction outside (0, 1).
    """
    if not 0.0 < train_fraction < 1.0:
        raise ValueError(f"train_fraction must be in (0, 1), got {train_fraction}")
    ordered = sorted(set(keys))
    perm = np.random.default_rng(seed).permutation(len(ordered))
    n_train = int(round(len(ordered) * train_fraction))
    train = sorted(ordered[i] for i in perm[:n_train])
    test = sorted(ordered[i] for i in perm[n_train:])
    return train, test
