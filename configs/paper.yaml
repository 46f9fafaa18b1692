# The paper's scale (docs/architecture.md §7): stages of 389, 415 and 429 frames; meant for a GPU.
seed: 0
workdir: outputs/paper
sim:
  camera: {width: 320, height: 288, fx: 252.0, fy: 252.0, depth_scale_m: 0.0001}
  train: {n_scenes: 40, frames_per_scene: 50, n_distractors: [2, 6], light_intensity: [0.7, 1.3], upright_probability: 0.6}
  stages:
    - name: stage1
      n_frames: 389
      seed: 1
      appearance: {light_intensity: 0.55, hue_shift_deg: 8.0, saturation: 0.8, specular: 0.3, color_temperature_shift: 0.3, rgb_noise: 0.02}
    - name: stage2
      n_frames: 415
      seed: 2
      appearance: {light_intensity: 1.5, hue_shift_deg: -6.0, saturation: 1.2, specular: 0.5, color_temperature_shift: -0.3, rgb_noise: 0.015}
    - name: stage3
      n_frames: 429
      seed: 3
      appearance: {light_intensity: 0.8, hue_shift_deg: 12.0, saturation: 0.9, specular: 0.2, color_temperature_shift: 0.5, rgb_noise: 0.025}
# Learned models at the paper's scale (meant for a GPU): larger crops, more points, long training.
pose:
  detector: {input_scale: 1.0, widths: [32, 64, 96, 128], epochs: 80, batch_size: 16}
  model: {crop_size: 96, max_points: 1000, baseline_points: 500, rgb_channels: 64, rgb_widths: [32, 64, 128], randla_dims: [16, 64, 128, 256], knn: 16, fusion_dims: [256, 128], refine_dims: [128, 512], loss_model_points: 500, refine_iterations: 2, pose_top_k: 1, recrop_points: null}
  train: {epochs_predict: 200, epochs_refine: 60, batch_size: 16, lr: 0.0001, refine_lr: 0.00005, crops_per_instance: 2, confidence_warmup_epochs: 10, num_threads: 16}
# Rounds: the paper's fine-tuning from the last weights.
round: {finetune_epochs_predict: 24, finetune_epochs_refine: 10, finetune_ema_decay: null, finetune_crops_per_instance: 2}
# Annotation at full quality.
annotate: {camera_poses: slam, icp_model_points: 30000, refine_camera_poses: 0, fusion_voxel_m: 0.002}

# Online phase (selfpose overlay): ICP tracking gates and the registration fall-back (lengths: each object's own).
online:
  min_agreement: 0.55
  registration: {attempts: 3}
