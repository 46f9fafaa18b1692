"""Initial poses for a labelling round made from a BOP scene's ground truth (shared by
tests/test_selflearn_flows.py and tests/test_round_promotion.py)."""

from __future__ import annotations

from pathlib import Path


def init_poses(scene: Path, out: Path, move) -> Path:
    """The scene's ground truth, each pose replaced by ``move(T_cam_obj)``: the initial poses
    (scene_gt.json format) of a labelling round, written to ``out``."""
    from selfpose.io import bop

    gt = bop.read_scene_gt(scene / "scene_gt.json")
    return bop.write_scene_gt(out, {f: [bop.GtInstance(i.obj_id, move(i.T_cam_obj)) for i in insts]
                                    for f, insts in gt.items()})
