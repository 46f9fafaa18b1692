"""Splits of frames.

- :func:`split_blocks`: the round's split of one captured sequence into contiguous blocks
  (train / validation / test, fractions ``round.split_fractions``, block order chosen by
  ``round.split_seed``, :func:`block_order`). Neighbouring frames of a walk are
  near-duplicates, so a frame-by-frame random split would leak the test frames into
  training (docs/architecture.md §7).
- :func:`split_blocks_balanced`: the same, with the blocks sharing out the frames that count
  (those the champion labelled) instead of all frames: the round's default.
- :func:`split_train_test`: the former seeded random 2/3 : 1/3 split of (scene, frame)
  keys, kept for callers outside the round; the round does not use it.
- :func:`hold_out_frames`: the validation hold-out inside training.
"""

from __future__ import annotations

import itertools
from collections.abc import Collection, Sequence

import numpy as np

BLOCKS: tuple[str, str, str] = ("train", "val", "test")
# the six orders of the blocks along a sequence; split_seed % 6 picks one, seed 0 the natural
# order (train first, then validation, then test)
BLOCK_ORDERS: tuple[tuple[str, str, str], ...] = tuple(itertools.permutations(BLOCKS))  # type: ignore[arg-type]


def block_order(seed: int) -> tuple[str, str, str]:
    """The order of the blocks along a sequence for ``seed``: ``BLOCK_ORDERS[seed % 6]``
    (seed 0: train, val, test; every order for seeds 0-5)."""
    return BLOCK_ORDERS[seed % len(BLOCK_ORDERS)]


def block_sizes(n: int, fractions: Sequence[float]) -> tuple[int, ...]:
    """Frames per block for ``n`` frames and ``fractions`` (one per block, each > 0, sum 1):
    ``floor(n * f)`` each, the remaining frames to the largest remainders (ties: the earlier
    block in ``fractions``), then a block left empty takes one frame from the largest. Each
    size is within one frame of ``n * f`` (one more off where a block under one frame was
    raised to one: e.g. 3 frames at 2/3, 1/6, 1/6 give 1, 1, 1). Raises ValueError if
    ``n`` < the number of blocks (every block needs a frame)."""
    k = len(fractions)
    if n < k:
        raise ValueError(f"{n} frame(s) cannot be split into {k} contiguous blocks: need at least {k}")
    raw = [n * f for f in fractions]
    sizes = [int(np.floor(r)) for r in raw]
    by_remainder = sorted(range(k), key=lambda i: (-(raw[i] - sizes[i]), i))
    for i in by_remainder[: n - sum(sizes)]:
        sizes[i] += 1
    for i in range(k):
        if sizes[i] == 0:
            sizes[max(range(k), key=lambda j: (sizes[j], -j))] -= 1
            sizes[i] = 1
    return tuple(sizes)


def check_fractions(fractions: Sequence[float]) -> None:
    """Raise ValueError unless ``fractions`` are 3 numbers, each > 0, summing to 1 (within 1e-3,
    so that 0.667, 0.167, 0.167 from a YAML file passes)."""
    if len(fractions) != len(BLOCKS):
        raise ValueError(f"split fractions need one value per block {BLOCKS}, got {list(fractions)}")
    if any(not f > 0 for f in fractions):
        raise ValueError(f"split fractions must each be > 0, got {list(fractions)}")
    if abs(sum(fractions) - 1.0) > 1e-3:
        raise ValueError(f"split fractions must sum to 1, got {list(fractions)} (sum {sum(fractions):.6g})")


def split_blocks(
    frame_ids: Sequence[int], fractions: Sequence[float] = (2 / 3, 1 / 6, 1 / 6),
    order: Sequence[str] = BLOCKS,
) -> dict[str, list[int]]:
    """Split the frames of one sequence into contiguous blocks, in frame order.

    ``frame_ids``: the sequence's frame ids (any order, duplicates ignored; sorted first).
    ``fractions``: the (train, val, test) shares, each > 0, summing to 1. ``order``: the
    blocks' order along the sequence (a permutation of ``("train", "val", "test")``, e.g.
    :func:`block_order`). Returns ``{"train": [...], "val": [...], "test": [...]}``, each
    sorted and contiguous in the sorted frame ids; every frame is in exactly one block and
    each block holds :func:`block_sizes` frames. Pure and deterministic. Raises ValueError
    for bad fractions or order, or fewer than 3 frames (each block needs one)."""
    check_fractions(fractions)
    if sorted(order) != sorted(BLOCKS):
        raise ValueError(f"order must be a permutation of {BLOCKS}, got {list(order)}")
    ids = sorted({int(f) for f in frame_ids})
    share = dict(zip(BLOCKS, fractions, strict=True))
    sizes = block_sizes(len(ids), [share[b] for b in order])
    out, start = {}, 0
    for b, size in zip(order, sizes, strict=True):
        out[b] = ids[start : start + size]
        start += size
    return {b: out[b] for b in BLOCKS}


def split_blocks_balanced(
    frame_ids: Sequence[int], counted: Collection[int], fractions: Sequence[float] = (2 / 3, 1 / 6, 1 / 6),
    order: Sequence[str] = BLOCKS,
) -> dict[str, list[int]]:
    """Split the frames of one sequence into contiguous blocks that share out the ``counted``
    frames (e.g. those the champion labelled) by ``fractions``, rather than all frames.

    A capture that sees its object only part of the time would otherwise give a block few or
    none of the frames that count. The ``counted`` frames (those of ``frame_ids``; others are
    ignored), sorted, are cut into :func:`block_sizes` runs in ``order``; each frame that does
    not count joins the block of the nearer counted frame (the earlier one on a tie), so the
    blocks stay contiguous in the sorted frame ids and cover every frame once. With fewer
    counted frames than blocks it is :func:`split_blocks`. Pure and deterministic. Raises
    ValueError as :func:`split_blocks` does."""
    check_fractions(fractions)
    if sorted(order) != sorted(BLOCKS):
        raise ValueError(f"order must be a permutation of {BLOCKS}, got {list(order)}")
    ids = sorted({int(f) for f in frame_ids})
    keep = sorted(set(ids) & {int(f) for f in counted})
    if len(keep) < len(BLOCKS):
        return split_blocks(ids, fractions, order)
    share = dict(zip(BLOCKS, fractions, strict=True))
    sizes = block_sizes(len(keep), [share[b] for b in order])
    block_of: list[str] = [b for b, size in zip(order, sizes, strict=True) for _ in range(size)]
    pos = np.searchsorted(keep, ids)  # index of the first counted frame at or after each frame
    out: dict[str, list[int]] = {b: [] for b in BLOCKS}
    for f, i in zip(ids, pos, strict=True):
        if i < len(keep) and keep[i] == f:
            k = i
        elif i == 0:
            k = 0
        elif i == len(keep):
            k = len(keep) - 1
        else:
            k = i - 1 if f - keep[i - 1] <= keep[i] - f else i
        out[block_of[k]].append(f)
    return out


def split_train_test(
    keys: list[tuple[str, int]], train_fraction: float = 2 / 3, seed: int = 0
) -> tuple[list[tuple[str, int]], list[tuple[str, int]]]:
    """Split (scene_id, frame_id) keys into (train, test), seeded and independent of input order.

    The keys are sorted first, then permuted with ``seed``; ``round(n * train_fraction)``
    go to train. Both outputs are sorted. Raises ValueError for a fraction outside (0, 1).
    Frame-level and random: not the round's split (that is :func:`split_blocks`)."""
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
