"""Builders of the seeded toy fine-tuning case (tests/test_finetune_gain.py and
tests/test_round_promotion.py): a "captured stage" of the toy object (selfpose.pose.toydata)
and a 6DPoseCNN champion trained briefly on random toy views, all small enough for the CPU.

The stage: the object standing still on a floor, the camera 1.1 m away walking a 60 deg
arc around it, shaded like toydata; :func:`recoloured` gives the object its part colours
permuted (an appearance the champion never saw).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from selfpose.config import named_config
from selfpose.geometry import invert_transform, look_at, make_transform, transform_points
from selfpose.io.models import ObjectModel, mesh_diameter, vertex_normals
from selfpose.pose.data import Frame, Instance, build_crop_items
from selfpose.pose.evaluate import evaluate_pose
from selfpose.pose.inference import PoseEstimator
from selfpose.pose.toydata import default_K, render_toy_frames, toy_object_model
from selfpose.pose.train import train_pose
from selfpose.render import SceneRenderer, mask_bbox

TINY = named_config("tiny").pose
W, H = 128, 112


def recoloured(model: ObjectModel) -> ObjectModel:
    """``model`` with its colour channels permuted (red parts turn green, blue ones red, ...)."""
    return ObjectModel(model.obj_id, model.vertices, model.faces, model.colors[:, [2, 0, 1]], model.normals,
                       model.diameter_m)


def turnable_toy_model(obj_id: int) -> ObjectModel:
    """The toy object made symmetric in shape, not in colour, under a half turn about its
    vertical axis: the deck centred, and beside the yellow marker a dark one where the half
    turn puts it. A pose turned 180 deg fits the depth exactly and is still wrong (the model
    declares no symmetry)."""
    m = toy_object_model(obj_id)  # 7 boxes of 36 per-face vertices: body, deck, marker, 4 wheels
    V, C = m.vertices.copy(), m.colors.copy()
    V[36:72, 0] -= 0.08  # the deck, centred
    marker = V[72:108] * [-1.0, -1.0, 1.0]  # the yellow marker turned half about z
    V, C = np.concatenate([V, marker]), np.concatenate([C, np.full((36, 3), 0.12)])
    F = np.concatenate([m.faces, m.faces[24:36] - 72 + len(m.vertices)])
    return ObjectModel(obj_id, V, F, C, vertex_normals(V, F), mesh_diameter(V))


def stage_walk(model: ObjectModel, n: int, light: float, seed: int, laps: int = 1) -> list[Frame]:
    """``n`` frames of ``model`` standing still on a floor, the camera 1.1 m away walking a
    60 deg arc around it ``laps`` times, back and forth (elevation 30-40 deg, small aim
    jitter), shaded like toydata."""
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
        t = laps * i / (n - 1) % 2  # along the arc and back: 0 -> 1 -> 0 ...
        az, el = np.deg2rad(30 + 60 * min(t, 2 - t)), np.deg2rad(35 + 5 * np.sin(i))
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


def train_config(seed: int, epochs: int, **update):
    """The tiny config's pose training settings at ``epochs`` prediction epochs, no refinement,
    learning rate 3e-3, one torch thread; ``update`` overrides more fields."""
    return TINY.train.model_copy(update={"epochs_predict": epochs, "epochs_refine": 0, "lr": 3e-3, "seed": seed,
                                         "num_threads": 1, **update})


def train_champion(out: Path, seed: int, model: ObjectModel | None = None,
                   epochs: int = 20) -> tuple[Path, ObjectModel]:
    """A champion trained ``epochs`` epochs on 16 random views (seeded) of ``model`` (default:
    the toy object): its checkpoint ``out/pose.pt`` and the object it knows."""
    sim, model = render_toy_frames(16, seed=21, width=W, height=H, model=model or toy_object_model())
    tc = train_config(seed, epochs)
    return train_pose(build_crop_items(sim, TINY.model, tc, seed=seed, train=True), [], {model.obj_id: model},
                      TINY.model, tc, out / "pose.pt", resume=False), model


def finetune(init: Path, frames: list[Frame], model: ObjectModel, out: Path, seed: int, epochs: int = 30) -> Path:
    """Fine-tune ``init`` on the labels of ``frames`` for ``epochs`` epochs (weight average
    0.98), as a round's fine-tuning would; returns ``out/pose.pt``."""
    cfg = train_config(seed, epochs, ema_decay=0.98)
    return train_pose(build_crop_items(frames, TINY.model, cfg, seed=seed, train=True), [], {model.obj_id: model},
                      TINY.model, cfg, out / "pose.pt", resume=False, init_checkpoint=init)


def auc(checkpoint: Path, frames: list[Frame], model: ObjectModel) -> float:
    """VOCap AUC of ``checkpoint`` on ``frames`` (ground-truth boxes)."""
    return evaluate_pose(PoseEstimator.load(checkpoint), frames, {model.obj_id: model},
                         use_gt_boxes=True).summary()["auc"]
