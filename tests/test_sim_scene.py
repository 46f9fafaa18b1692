"""Generated BOP scenes: ground truth self-consistent, masks and gt_info coherent,
frames table, camera poses, seeded reproducibility (configs/tiny.yaml-sized data)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from selfpose.config import named_config
from selfpose.geometry import invert_transform, transform_from_list
from selfpose.io.bop import (
    depth_path,
    read_depth,
    read_mask,
    read_rgb,
    read_scene_camera,
    read_scene_gt,
    read_scene_gt_info,
)
from selfpose.io.files import read_json
from selfpose.io.models import load_model
from selfpose.io.schemas import FRAMES
from selfpose.io.store import read_table
from selfpose.render import mask_bbox, render_object_depth
from selfpose.sim.noise import axial_sigma, depth_edges
from selfpose.sim.robot import make_distractor
from selfpose.sim.scene import (
    SHIPPED_MODELS_DIR,
    build_world,
    camera_matrix,
    generate_dataset,
    generate_stage,
    render_frame,
)
from selfpose.sim.trajectory import head_mounted_trajectory

CFG = named_config("tiny")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    out = tmp_path_factory.mktemp("synth")
    ref = generate_dataset(CFG, out)
    return out, ref.path


def _scenes(out: Path) -> list[Path]:
    return sorted((out / "scenes").iterdir())


def test_layout_and_frames_table(dataset: tuple[Path, Path]) -> None:
    out, table_path = dataset
    names = [p.name for p in _scenes(out)]
    sims = [f"sim_{i:04d}" for i in range(CFG.sim.train.n_scenes)]
    assert names == sims + [s.name for s in CFG.sim.stages] == sims + ["stage1", "stage2"]
    assert (out / "models" / "obj_000001.ply").read_bytes() == (SHIPPED_MODELS_DIR / "obj_000001.ply").read_bytes()
    table = read_table(table_path, FRAMES)
    n_expected = CFG.sim.train.n_scenes * CFG.sim.train.frames_per_scene + sum(s.n_frames for s in CFG.sim.stages)
    assert table.num_rows == n_expected
    rows = table.to_pylist()
    for r in rows[:3] + rows[-3:]:
        assert Path(r["rgb_path"]).is_file() and Path(r["depth_path"]).is_file()
        assert (r["width"], r["height"]) == (160, 144)
        assert 0.3 < r["valid_depth_fraction"] <= 1.0
    for sd in _scenes(out):
        for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"):
            assert (sd / name).is_file()
        assert (sd / "groundtruth_camera_poses.json").is_file() == sd.name.startswith("stage")


def test_depth_matches_model_rendered_at_gt(dataset: tuple[Path, Path]) -> None:
    """Noisy depth vs the model alone rendered at the GT pose, on visible valid pixels."""
    out, _ = dataset
    model = load_model(out / "models", 1)
    K, w, h = camera_matrix(CFG)
    inside, total, checked = 0, 0, 0
    for sd in _scenes(out):
        cams, gt = read_scene_camera(sd), read_scene_gt(sd / "scene_gt.json")
        for fid in list(cams)[::3]:
            np.testing.assert_allclose(cams[fid].K, K)
            (inst,) = gt[fid]  # distractors are not labelled
            assert inst.obj_id == 1
            ref = render_object_depth(model.vertices, model.faces, inst.T_cam_obj, K, w, h)
            noisy = read_depth(sd, fid, cams[fid].depth_scale_m)
            vis = read_mask(sd, fid, 0, visib=True)
            sel = vis & (noisy > 0) & ~depth_edges(ref, CFG.sim.noise.edge_jump_m)
            err = np.abs(noisy[sel] - ref[sel])
            inside += int((err < 4 * axial_sigma(ref[sel], CFG.sim.noise) + 1e-4).sum())
            total += int(sel.sum())
            # The silhouette of the model alone is the written mask.
            full = read_mask(sd, fid, 0, visib=False)
            assert (full == (ref > 0)).mean() > 0.998
            checked += 1
    assert checked >= 8 and total > 2000
    assert inside / total >= 0.99, inside / total


def test_clean_depth_within_1mm() -> None:
    model = load_model(SHIPPED_MODELS_DIR, 1)
    rng = np.random.default_rng(0)
    T_wo = np.eye(4)
    T_wo[:3, 3] = [0.0, 0.0, 0.125]
    dist = make_distractor(rng)
    T_wd = np.eye(4)
    T_wd[:3, 3] = [0.45, 0.0, dist.extent_m[2] / 2]
    world = build_world([model], [T_wo], [dist], [T_wd], rng, CFG.sim.stages[0].appearance, 3.0)
    K, w, h = camera_matrix(CFG)
    cams = head_mounted_trajectory(CFG.sim.stages[0], T_wo[:3, 3], 6)
    for T in cams:
        fr = render_frame(world, K, w, h, T, CFG.sim.noise, rng)
        ref = render_object_depth(model.vertices, model.faces, fr.gt[0].T_cam_obj, K, w, h)
        vis = fr.masks_visib[0]
        assert vis.sum() > 300
        assert np.abs(fr.depth_clean[vis] - ref[vis]).max() < 1e-3
        np.testing.assert_allclose(fr.gt[0].T_cam_obj, invert_transform(T) @ T_wo, atol=1e-12)
        assert not (vis & ~fr.masks[0]).any()


def test_masks_and_gt_info_consistent(dataset: tuple[Path, Path]) -> None:
    out, _ = dataset
    model = load_model(out / "models", 1)
    n_cut = 0  # frames whose object reaches outside the image
    for sd in _scenes(out):
        info = read_scene_gt_info(sd / "scene_gt_info.json")
        cams = read_scene_camera(sd)
        gts = read_scene_gt(sd / "scene_gt.json")
        assert set(info) == set(cams)
        for fid, (gi,) in info.items():
            full, vis = read_mask(sd, fid, 0, False), read_mask(sd, fid, 0, True)
            depth = read_depth(sd, fid, cams[fid].depth_scale_m)
            assert not (vis & ~full).any()
            # BOP: px_count_all is the whole silhouette, outside the image too (a 3x canvas)
            T = gts[fid][0].T_cam_obj
            K3 = cams[fid].K.copy()
            K3[:2, 2] += (160, 144)
            whole = int((render_object_depth(model.vertices, model.faces, T, K3, 480, 432) > 0).sum())
            assert gi.px_count_all == pytest.approx(whole, rel=0.003, abs=2) and gi.px_count_all >= full.sum() > 0
            if full[0].any() or full[-1].any() or full[:, 0].any() or full[:, -1].any():
                n_cut += gi.px_count_all > full.sum()
            else:
                assert gi.px_count_all == full.sum()
            assert gi.px_count_visib == vis.sum()
            assert gi.px_count_valid == (full & (depth > 0)).sum()
            assert gi.visib_fract == pytest.approx(vis.sum() / gi.px_count_all)
            assert gi.bbox_obj == mask_bbox(full) and gi.bbox_visib == mask_bbox(vis)
            assert read_rgb(sd, fid).shape == (144, 160, 3)


def test_stage_camera_poses(dataset: tuple[Path, Path]) -> None:
    out, _ = dataset
    sd = out / "scenes" / "stage1"
    gt_cam = {int(k): transform_from_list(v["T_world_cam"]) for k, v in read_json(sd / "groundtruth_camera_poses.json").items()}
    cams, gt = read_scene_camera(sd), read_scene_gt(sd / "scene_gt.json")
    assert set(gt_cam) == set(cams) == set(range(CFG.sim.stages[0].n_frames))
    # The object is still: T_world_obj = T_world_cam @ T_cam_obj is the same in every frame.
    T_wo = [gt_cam[f] @ gt[f][0].T_cam_obj for f in sorted(gt)]
    for T in T_wo:
        np.testing.assert_allclose(T, T_wo[0], atol=1e-9)
    assert T_wo[0][2, 2] > 0.99  # standing upright on the floor
    # Device poses drift away from the true ones, slowly.
    drift = [np.linalg.norm(cams[f].T_world_cam[:3, 3] - gt_cam[f][:3, 3]) for f in sorted(cams)]
    assert drift[0] < 1e-6 and 0 < drift[-1] < 0.05
    sim_cams = read_scene_camera(out / "scenes" / "sim_0000")
    assert all(c.T_world_cam is not None for c in sim_cams.values())


def test_same_seed_same_bytes(tmp_path: Path, dataset: tuple[Path, Path]) -> None:
    out, _ = dataset
    stage = CFG.sim.stages[0]
    again = generate_stage(CFG, stage, out / "models", tmp_path)
    for fid in range(stage.n_frames):
        assert depth_path(again, fid).read_bytes() == depth_path(out / "scenes" / "stage1", fid).read_bytes()
    other = generate_stage(CFG, stage.model_copy(update={"seed": 99}), out / "models", tmp_path / "b")
    assert depth_path(other, 0).read_bytes() != depth_path(again, 0).read_bytes()


def test_an_object_half_out_of_view_counts_its_whole_silhouette() -> None:
    """BOP's scene_gt_info: px_count_all is the whole silhouette (outside the image too), so an
    object with about half its silhouette outside the image has visib_fract about 0.5."""
    model = load_model(SHIPPED_MODELS_DIR, 1)
    world = build_world([model], [np.eye(4)], [], [], np.random.default_rng(0), CFG.sim.stages[0].appearance, 3.0)
    K, w, h = camera_matrix(CFG)
    T_wc = np.eye(4)
    T_wc[:3, 3] = [0.0, 0.0, -1.5]  # looking along +z at the object, 1.5 m away
    whole = render_frame(world, K, w, h, T_wc, CFG.sim.noise, np.random.default_rng(1)).gt_info[0]
    assert whole.visib_fract == pytest.approx(1.0) and whole.px_count_all == whole.px_count_visib
    K_cut = K.copy()
    K_cut[0, 2] = 0.0  # the principal point on the left edge: the left half of the view is cut off
    cut = render_frame(world, K_cut, w, h, T_wc, CFG.sim.noise, np.random.default_rng(1)).gt_info[0]
    assert cut.px_count_all == pytest.approx(whole.px_count_all, rel=0.01)
    assert 0.3 < cut.visib_fract < 0.7 and cut.px_count_visib < 0.7 * whole.px_count_visib
