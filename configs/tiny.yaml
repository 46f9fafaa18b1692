# Tests: seconds, not minutes.
seed: 0
workdir: outputs/tiny
sim:
  camera: {width: 160, height: 144, fx: 126.0, fy: 126.0, depth_scale_m: 0.0001}
  train: {n_scenes: 3, frames_per_scene: 8, n_distractors: [1, 2], light_intensity: [0.7, 1.3], upright_probability: 1.0}
  physics_steps: 400
  stages:
    - {name: stage1, n_frames: 12, seed: 1, arc_deg: 15.0, appearance: {light_intensity: 0.6, hue_shift_deg: 8.0}}
    - {name: stage2, n_frames: 12, seed: 2, arc_deg: 15.0, appearance: {light_intensity: 1.4, hue_shift_deg: -6.0}}
pose:
  detector: {widths: [8, 16, 16, 32], epochs: 30, batch_size: 4}
  model: {crop_size: 32, max_points: 96, baseline_points: 64, rgb_channels: 8, rgb_widths: [8, 8, 16], randla_dims: [8, 16], knn: 8, fusion_dims: [32, 16], refine_dims: [16, 32], loss_model_points: 50, pose_top_k: 1, recrop_points: null}
  train: {epochs_predict: 12, epochs_refine: 2, batch_size: 4, lr: 0.001, refine_lr: 0.0005, confidence_warmup_epochs: 0, num_threads: 1}
# Rounds: short fine-tuning, one crop per label (the shipped defaults train 12 + 5 epochs of 4 crops per label).
round: {finetune_epochs_predict: 8, finetune_epochs_refine: 3, finetune_ema_decay: 0.98, finetune_crops_per_instance: 1}
# Annotation on tiny scenes.
annotate: {camera_poses: slam, icp_model_points: 8000, refine_camera_poses: 0}

# Online phase (selfpose overlay): ICP tracking gates and the registration fall-back (lengths: each object's own).
online:
  min_agreement: 0.55
  registration: {attempts: 2}
