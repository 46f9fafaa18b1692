"""Seeded splits of frames: the train/test split of pseudo-labelled frames (2/3 : 1/3 by
default, :func:`split_train_test`) and the validation hold-out of training
(:func:`hold_out_frames`)."""

from __future__ import annotations

import numpy as np


def split_train_test(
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


def hold_out_frames(frames: list, fraction: float, seed: int) -> tuple[list, list]:
    """Seeded random split of ``frames`` into (kept, held out), both in input order: the held
    out get ``round(n * fraction)``, at least 1 if n > 1 and ``fraction`` > 0, and never all."""
    n = len(frames)
    n_val = min(max(1 if n > 1 and fraction > 0 else 0, round(n * fraction)), max(n - 1, 0))
    order = np.random.default_rng(seed).permutation(n)
    val = set(order[:n_val].tolist())
    return [f for i, f in enumerate(frames) if i not in val], [f for i, f in enumerate(frames) if i in val]
