"""Fine-tuning on correct labels of a new-looking stage raises the AUC on its held-out frames.

A fixed, seeded tiny case on the CPU: a champion 6DPoseCNN trained briefly on random views
of the toy object (selfpose.pose.toydata), then a "captured stage" the champion never saw:
the object recoloured (its part colours permuted) under dim light, the camera walking a
60 deg arc around it. Fine-tuned from the champion on correct labels of two thirds of the
walk, the model is scored (ADD, VOCap AUC, ground-truth boxes) on the other third, every
third frame, against the champion on the same frames. The builders are in tests/toy_stage.py.

Across seeds 0-4 (this file's settings, 2-core CPU, one torch thread) the gain was
+81.0, +76.1, +42.5, +59.6, +62.9 AUC points (champion 0.0 / 0.0 / 16.7 / 0.0 / 0.0);
the test asserts +25.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from toy_stage import auc, finetune, recoloured, stage_walk, train_champion

from selfpose.pose.toydata import toy_object_model

pytestmark = pytest.mark.slow

SEED = 0
MIN_GAIN = 25.0


def finetune_gain(tmp: Path, seed: int = SEED) -> tuple[float, float]:
    """(champion AUC, fine-tuned AUC) on the held-out stage frames of the fixed case."""
    torch.set_num_threads(1)
    champ, model = train_champion(tmp / "champion", seed)
    stage = stage_walk(recoloured(toy_object_model()), 18, light=0.45, seed=5)
    train_frames = [f for f in stage if f.frame_id % 3 != 2]
    test_frames = [f for f in stage if f.frame_id % 3 == 2]
    ft = finetune(champ, train_frames, model, tmp / "finetune", seed)
    return auc(champ, test_frames, model), auc(ft, test_frames, model)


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
