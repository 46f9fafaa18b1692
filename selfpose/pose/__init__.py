"""Learned models: YOLO-style detector, 6DPoseCNN (RandLA-Net + CNN, per-point fusion),
the DenseFusion-style baseline, their losses, data, training, evaluation and inference."""
