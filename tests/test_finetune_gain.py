"""Fine-tuning on correct labels of a new-looking stage raises the AUC on its held-out frames.

A fixed, seeded tiny case on the CPU: a champion 6DPoseCNN trained briefly on random views
of the toy object (selfpose.pose.toydata), then a "captured stage" the champion never saw:
the object recoloured (its part colours permuted) under dim light, the camera walking a
60 deg arc around it. Fine-tuned from the champion on correct labels of two thirds of the
walk, the model is scored (ADD, VOCap AUC, ground-truth boxes) on the other third, every
third frame, against the champion on the same frames.

Across seeds 0-4 (this file's settings, 2-core CPU, one torch thread) the gain was
+81.0, +76.1, +42.5, +59.6, +62.9 AUC points (champion 0.0 / 0.0 / 16.7 / 0.0 / 0.0);
the test asserts +25.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from selfpose.config import named_config
from selfpose.geometry import invert_transform, look_at, make_transform, transform_points
from selfpose.io.models import ObjectModel
from selfpose.pose.data import Frame, Instance, build_crop_items
from selfpose.pose.evaluate import evaluate_pose
from selfpose.pose.inference import PoseEstimator
from selfpose.pose.toydata import default_K, render_toy_frames, toy_object_model
from selfpose.pose.train import train_pose
from selfpose.render import SceneRenderer, mask_bbox

pytestmark = pytest.mark.slow

TINY = named_config("tiny").pose
W, H = 128, 112
SEED = 0
MIN_GAIN = 25.0


def _stage_walk(model: ObjectModel, n: int, light: float, seed: int) -> list[Frame]:
    """``n`` frames of ``model`` standing still on a floor, the camera 1.1 m away walking a
    60 deg arc around it (elevation 30-40 deg, small aim jitter), shaded like toydata."""
    rng = np.random.default_rng(seed)
    K = default_K(W, H)
    T_world_obj = make_transform(np.eye(3), [0.0, 0.0, -model.vertices[:, 2].min()])
    r = SceneRenderer()
    r.add_mesh(transform_points(T_world_obj, model.vertices), model.faces)
    r.add_mesh(np.array([[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], float), np.array([[0, 1, 2], [0, 2, 3]], np.int32))
    face_col = model.colors[model.faces[:, 0]]
    light_dir = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
    frames = []
    for i in range(n):
        az, el = np.deg2rad(30 + 60 * i / (n - 1)), np.deg2rad(35 + 5 * np.sin(i))
        target = T_world_obj[:3, 3] + rng.normal(0, 0.02, 3)
        T_world_cam = look_at(target + 1.1 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]),
                              target)
        res = r.render(K, W, H, T_world_cam)
        obj = res.geometry == 0
        col = np.full((H, W, 3), 0.55)
        col[obj] = face_col[res.primitive[obj]]
        shade = 0.3 + light * np.clip(np.abs(res.normal_world @ light_dir), 0, 1)
        rgb = np.clip(col * shade[..., None] + rng.normal(0, 0.01, col.shape), 0, 1)
        depth = res.depth + rng.normal(0, 0.001, res.depth.shape).astype(np.float32) * (res.depth > 0)
        frames.append(Frame(rgb=(rgb * 255).astype(np.uint8), depth_m=depth.astype(np.float32), K=K,
                            instances=[Instance(model.obj_id, invert_transform(T_world_cam) @ T_world_obj, obj,
                                                mask_bbox(obj))],
                            scene_id="stage", frame_id=i, T_world_cam=T_world_cam))
    return frames


def _auc(checkpoint: Path, frames: list[Frame], model: ObjectModel) -> float:
    return evaluate_pose(PoseEstimator.load(checkpoint), frames, {1: model}, use_gt_boxes=True).summary()["auc"]


def finetune_gain(tmp: Path, seed: int = SEED) -> tuple[float, float]:
    """(champion AUC, fine-tuned AUC) on the held-out stage frames of the fixed case."""
    torch.set_num_threads(1)
    sim, model = render_toy_frames(16, seed=21, width=W, height=H)
    m0 = toy_object_model()
    stage = _stage_walk(ObjectModel(m0.obj_id, m0.vertices, m0.faces, m0.colors[:, [2, 0, 1]], m0.normals,
                                    m0.diameter_m), 18, light=0.45, seed=5)
    train_frames = [f for f in stage if f.frame_id % 3 != 2]
    test_frames = [f for f in stage if f.frame_id % 3 == 2]
    tc = TINY.train.model_copy(update={"epochs_predict": 20, "epochs_refine": 0, "lr": 3e-3, "seed": seed,
                                       "num_threads": 1})
    champ = train_pose(build_crop_items(sim, TINY.model, tc, seed=seed, train=True), [], {1: model}, TINY.model, tc,
                       tmp / "champion" / "pose.pt", resume=False)
    ft_cfg = tc.model_copy(update={"epochs_predict": 30, "ema_decay": 0.98})
    ft = train_pose(build_crop_items(train_frames, TINY.model, ft_cfg, seed=seed, train=True), [], {1: model},
                    TINY.model, ft_cfg, tmp / "finetune" / "pose.pt", resume=False, init_checkpoint=champ)
    return _auc(champ, test_frames, model), _auc(ft, test_frames, model)


def test_finetune_on_correct_labels_raises_the_auc(tmp_path: Path) -> None:
    before, after = finetune_gain(tmp_path)
    assert after - before > MIN_GAIN, (before, after)
    assert after > 40.0, (before, after)  # the fine-tuned model really places the object


if __name__ == "__main__":  # the seed sweep quoted above: python tests/test_finetune_gain.py 0 1 2 3 4
    import sys
    import tempfile

    for s in map(int, sys.argv[1:] or ["0"]):
        with tempfile.TemporaryDirectory() as d:
            b, a = finetune_gain(Path(d), s)
            print(f"seed {s}: champion AUC {b:.1f} -> fine-tuned {a:.1f} (gain {a - b:+.1f})", flush=True)
