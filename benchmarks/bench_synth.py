"""Generator throughput (frames/s) at 320x288: a captured sequence of 100 frames (robot +
3 distractors) and physics training scenes (robot + 2-5 distractors), with and without
the one-off physics drop, and the CPU time per frame (the machine is shared: wall-clock
rates depend on its load). Writes ``results/synth.{json,md}``."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from benchmarks.common import markdown, write_results
from selfpose.config import named_config
from selfpose.sim.scene import (
    SHIPPED_MODELS_DIR,
    SceneWriter,
    _drop_world,
    _scene_models,
    camera_matrix,
)
from selfpose.sim.trajectory import head_mounted_trajectory, random_training_cameras

N_FRAMES = 100


def _time_scene(cfg, world, cams, out: Path) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process, all threads) to render and write."""
    writer = SceneWriter(out, world, cfg, seed=0)
    t0, c0 = time.perf_counter(), time.process_time()
    for fid, T in enumerate(cams):
        writer.add(fid, T, T, keep_gt_camera=True)
    writer.close()
    return time.perf_counter() - t0, time.process_time() - c0


def main() -> None:
    cfg = named_config("default")
    K, w, h = camera_matrix(cfg)
    models = _scene_models(SHIPPED_MODELS_DIR)
    records = []
    with tempfile.TemporaryDirectory() as tmp, threadpool_limits(1, "blas"):
        for workers in (1, 2):
            c = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"write_workers": workers})})
            stage = c.sim.stages[0].model_copy(update={"n_frames": N_FRAMES})
            for kind in ("captured", "training"):
                rng = np.random.default_rng(1)
                t0 = time.perf_counter()
                if kind == "captured":
                    world = _drop_world(models, stage.n_distractors, rng, c.sim.physics_steps, stage.appearance, True, 3.2)
                    cams = head_mounted_trajectory(stage, world.targets[0][1][:3, 3], N_FRAMES)
                else:
                    world = _drop_world(models, 4, rng, c.sim.physics_steps, c.sim.train.appearance, False, 3.3)
                    cams = random_training_cameras(c.sim.train, rng, world.targets[0][1][:3, 3], N_FRAMES)
                setup = time.perf_counter() - t0
                render, cpu = _time_scene(c, world, cams, Path(tmp) / f"{kind}_{workers}")
                records.append(
                    {
                        "sequence": kind,
                        "resolution": f"{w}x{h}",
                        "frames": N_FRAMES,
                        "workers": workers,
                        "physics_setup_s": setup,
                        "render_write_s": render,
                        "fps_render_write": N_FRAMES / render,
                        "fps_incl_physics": N_FRAMES / (render + setup),
                        # CPU time per frame: the load-independent cost; 2 idle cores give
                        # at most 2000 / cpu_ms_per_frame frames/s.
                        "cpu_ms_per_frame": 1000 * cpu / N_FRAMES,
                    }
                )
                print(records[-1], flush=True)
    cols = ["sequence", "resolution", "frames", "workers", "physics_setup_s", "render_write_s",
            "fps_render_write", "fps_incl_physics", "cpu_ms_per_frame"]
    write_results("synth", records, markdown(records, cols))


if __name__ == "__main__":
    main()
