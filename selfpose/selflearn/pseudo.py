"""The pseudo-labelled dataset of one self-learning round.

The annotation module writes, per captured scene, BOP labels into its own folder
(``scene_gt.json``, ``scene_gt_info.json``, ``mask/``, ``mask_visib/``). A round splits
the labelled frames 2/3 : 1/3 (seeded) and lays them out as a BOP dataset the trainer
reads directly, without copying images:

- ``ROUND/pseudo/models`` -> the models folder;
- ``ROUND/pseudo/scenes/<scene>_train``: the pseudo-labels of the train frames;
- ``ROUND/pseudo/scenes/<scene>_test``: the test frames, labelled with the scene's ground
  truth when it has ``scene_gt.json`` (the benchmark protocol, docs/architecture.md §7), else with the
  pseudo-labels.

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
from selfpose.split import split_train_test

SPLIT = pa.schema([("scene_id", pa.string()), ("frame_id", pa.int64()), ("split", pa.string())])


@dataclass(frozen=True)
class AnnotatedScene:
    """A captured scene and the folder its annotation wrote labels to."""

    scene_id: str
    scene_dir: Path
    labels_dir: Path


@dataclass(frozen=True)
class PseudoDataset:
    """The round's dataset folder, its train/test scene ids, the split table and test label source."""

    dataset_dir: Path
    train_scenes: list[str]
    test_scenes: list[str]
    split: TableRef
    test_labels: str  # "ground_truth" or "pseudo"
    n_train: int
    n_test: int


def labelled_frames(labels_dir: Path) -> list[int]:
    """Frame ids with at least one label in an annotation output folder."""
    gt = read_json(labels_dir / "scene_gt.json")
    return sorted(int(k) for k, v in gt.items() if v)


def _link(target: Path, link: Path) -> None:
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
        _link(src / sub, dst / sub)
    shutil.copyfile(src / "scene_camera.json", dst / "scene_camera.json")
    for name in ("scene_gt.json", "scene_gt_info.json"):
        if (label_dir / name).is_file():
            _subset_json(label_dir / name, frames, dst / name)
    for sub in ("mask", "mask_visib"):
        if (label_dir / sub).is_dir():
            _link(label_dir.resolve() / sub, dst / sub)


def build_pseudo_dataset(
    scenes: list[AnnotatedScene], models_dir: Path, round_dir: Path, seed: int, train_fraction: float = 2 / 3
) -> PseudoDataset:
    """Split the labelled frames of ``scenes`` (seeded, 2/3 : 1/3) and lay out the round's
    dataset under ``round_dir/pseudo``; the split is stored as a Parquet table in
    ``round_dir/tables/split``. Raises InputError if no scene has any label."""
    keys = [(s.scene_id, f) for s in scenes for f in labelled_frames(s.labels_dir)]
    if len(keys) < 3:
        raise InputError(round_dir, f"only {len(keys)} pseudo-labelled frames: a round needs at least 3")
    train, test = split_train_test(keys, train_fraction, seed)
    ds = round_dir / "pseudo"
    (ds / "scenes").mkdir(parents=True, exist_ok=True)
    _link(Path(models_dir).resolve(), ds / "models")
    use_gt = all((s.scene_dir / "scene_gt.json").is_file() and (s.scene_dir / "mask_visib").is_dir() for s in scenes)
    train_ids, test_ids = [], []
    for s in scenes:
        tr = [f for sid, f in train if sid == s.scene_id]
        te = [f for sid, f in test if sid == s.scene_id]
        if tr:
            _write_scene(s, tr, s.labels_dir, ds / "scenes" / f"{s.scene_id}_train")
            train_ids.append(f"{s.scene_id}_train")
        if te:
            _write_scene(s, te, s.scene_dir if use_gt else s.labels_dir, ds / "scenes" / f"{s.scene_id}_test")
            test_ids.append(f"{s.scene_id}_test")
    rows = [{"scene_id": sid, "frame_id": f, "split": "train"} for sid, f in train]
    rows += [{"scene_id": sid, "frame_id": f, "split": "test"} for sid, f in test]
    ref = write_table(round_dir / "tables", "split", to_table(rows, SPLIT))
    return PseudoDataset(ds, train_ids, test_ids, ref, "ground_truth" if use_gt else "pseudo", len(train), len(test))

