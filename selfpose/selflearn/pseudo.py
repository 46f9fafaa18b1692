"""The pseudo-labelled dataset of one self-learning round.

The annotation module writes, per captured scene, BOP labels into its own folder
(``scene_gt.json``, ``scene_gt_info.json``, ``mask/``, ``mask_visib/``). A round splits
**every frame of each scene** (labelled or not) into contiguous blocks, train /
validation / test (``round.split_fractions``, block order from ``round.split_seed``:
selfpose.split.split_blocks), and lays them out as a BOP dataset the trainer and the
evaluation read directly, without copying images:

- ``ROUND/pseudo/models`` -> the models folder;
- ``ROUND/pseudo/scenes/<scene>_train``: the train block's frames that the champion
  labelled, with their pseudo-labels (fine-tuning);
- ``ROUND/pseudo/scenes/<scene>_val`` and ``<scene>_test``: with ground truth (every scene
  of the round has ``scene_gt.json`` and ``mask_visib/``: the benchmark protocol,
  docs/architecture.md §7) **every** frame of the block, labelled with the ground truth, so
  that a frame the champion failed to label is still scored (a model that finds nothing
  there scores an infinite error: a miss in the AUC, selfpose.pose.evaluate); without
  ground truth (a user's scene) only the block's labelled frames, with their pseudo-labels
  (an unlabelled frame has nothing to be scored against).

Images and masks are symbolic links to the captured scene and to the annotation output.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from selfpose.errors import InputError
from selfpose.io.files import atomic_write_json, read_json
from selfpose.io.store import TableRef, to_table, write_table
from selfpose.split import BLOCKS, block_order, split_blocks, split_blocks_balanced

# one row per frame of every scene: its block and whether the champion labelled it
SPLIT = pa.schema([("scene_id", pa.string()), ("frame_id", pa.int64()), ("split", pa.string()),
                   ("labelled", pa.bool_())])


@dataclass(frozen=True)
class AnnotatedScene:
    """A captured scene and the folder its annotation wrote labels to."""

    scene_id: str
    scene_dir: Path
    labels_dir: Path


@dataclass(frozen=True)
class PseudoDataset:
    """The round's dataset folder, its train / validation / test scene ids, the split table
    and the label source of validation and test (``"ground_truth"`` or ``"pseudo"``).

    ``n_train``: labelled train-block frames (fine-tuned on); ``n_val`` / ``n_test``: the
    frames scored in each block; ``n_val_unlabelled`` / ``n_test_unlabelled``: of those, the
    ones the champion did not label (0 without ground truth, where they are left out);
    ``n_frames``: all frames of the scenes."""

    dataset_dir: Path
    train_scenes: list[str]
    val_scenes: list[str]
    test_scenes: list[str]
    split: TableRef
    test_labels: str  # "ground_truth" or "pseudo"
    n_train: int
    n_val: int
    n_test: int
    n_val_unlabelled: int
    n_test_unlabelled: int
    n_frames: int


def labelled_frames(labels_dir: Path) -> list[int]:
    """Frame ids with at least one label in an annotation output folder."""
    gt = read_json(labels_dir / "scene_gt.json")
    return sorted(int(k) for k, v in gt.items() if v)


def link_path(target: Path, link: Path) -> None:
    """Make ``link`` a symbolic link to ``target`` (kept if it is one already; a file, link or
    folder there is replaced)."""
    if link.is_symlink() or link.exists():
        if link.is_symlink() and Path(os.readlink(link)) == target:
            return
        if link.is_dir() and not link.is_symlink():
            shutil.rmtree(link)
        else:
            link.unlink()
    link.symlink_to(target, target_is_directory=target.is_dir())


def _subset_json(src: Path, frames: list[int], dst: Path) -> None:
    raw = read_json(src)
    keep = {str(f) for f in frames}
    atomic_write_json(dst, {k: v for k, v in raw.items() if k in keep})


def _write_scene(scene: AnnotatedScene, frames: list[int], label_dir: Path, dst: Path) -> None:
    """One BOP scene of ``frames``: images from the capture, labels from ``label_dir``."""
    dst.mkdir(parents=True, exist_ok=True)
    src = scene.scene_dir.resolve()
    for sub in ("rgb", "depth"):
        link_path(src / sub, dst / sub)
    shutil.copyfile(src / "scene_camera.json", dst / "scene_camera.json")
    for name in ("scene_gt.json", "scene_gt_info.json"):
        if (label_dir / name).is_file():
            _subset_json(label_dir / name, frames, dst / name)
    for sub in ("mask", "mask_visib"):
        if (label_dir / sub).is_dir():
            link_path(label_dir.resolve() / sub, dst / sub)


def scene_frames(scene_dir: Path) -> list[int]:
    """All frame ids of a BOP scene (the keys of its ``scene_camera.json``), sorted."""
    return sorted(int(k) for k in read_json(Path(scene_dir) / "scene_camera.json"))


def build_pseudo_dataset(
    scenes: list[AnnotatedScene], models_dir: Path, round_dir: Path, seed: int,
    fractions: tuple[float, float, float] = (2 / 3, 1 / 6, 1 / 6), balance: str = "labelled",
) -> PseudoDataset:
    """Split every frame of each scene into contiguous train / validation / test blocks
    (``fractions`` of the frames the champion labelled, ``balance="labelled"``:
    :func:`~selfpose.split.split_blocks_balanced`, or of all frames, ``"frames"``; block order
    ``block_order(seed)``) and lay out the round's dataset under
    ``round_dir/pseudo`` (module docstring). The split, one row per frame with its block and
    whether the champion labelled it, is stored as a Parquet table in
    ``round_dir/tables/split``. Raises InputError for a scene of fewer than 3 frames, or
    when the train blocks hold no labelled frame, or (without ground truth) the
    validation or test blocks hold none."""
    use_gt = all((s.scene_dir / "scene_gt.json").is_file() and (s.scene_dir / "mask_visib").is_dir() for s in scenes)
    order = block_order(seed)
    ds = round_dir / "pseudo"
    (ds / "scenes").mkdir(parents=True, exist_ok=True)
    link_path(Path(models_dir).resolve(), ds / "models")
    ids: dict[str, list[str]] = {b: [] for b in BLOCKS}
    n = {b: 0 for b in BLOCKS}
    unlabelled = {b: 0 for b in BLOCKS}
    rows = []
    for s in scenes:
        frames = scene_frames(s.scene_dir)
        labelled = set(labelled_frames(s.labels_dir))
        try:
            blocks = (split_blocks_balanced(frames, labelled, fractions, order) if balance == "labelled"
                      else split_blocks(frames, fractions, order))
        except ValueError as err:
            raise InputError(s.scene_dir, f"cannot split the scene into train / validation / test blocks: {err}") \
                from None
        for b in BLOCKS:
            rows += [{"scene_id": s.scene_id, "frame_id": f, "split": b, "labelled": f in labelled}
                     for f in blocks[b]]
            scored = [f for f in blocks[b] if f in labelled or (use_gt and b != "train")]
            if not scored:
                continue
            label_dir = s.scene_dir if use_gt and b != "train" else s.labels_dir
            _write_scene(s, scored, label_dir, ds / "scenes" / f"{s.scene_id}_{b}")
            ids[b].append(f"{s.scene_id}_{b}")
            n[b] += len(scored)
            unlabelled[b] += sum(f not in labelled for f in scored)
    for b in BLOCKS:
        if not n[b]:
            what = "pseudo-labelled frames to fine-tune on" if b == "train" else "pseudo-labelled frames to score"
            raise InputError(round_dir, f"the {'validation' if b == 'val' else b} block(s) hold no {what} "
                                        f"(split {list(fractions)}, block order {list(order)})")
    ref = write_table(round_dir / "tables", "split", to_table(rows, SPLIT))
    return PseudoDataset(ds, ids["train"], ids["val"], ids["test"], ref, "ground_truth" if use_gt else "pseudo",
                         n["train"], n["val"], n["test"], unlabelled["val"], unlabelled["test"], len(rows))
