# The main job (`make run`): small enough to finish on a 2-core CPU in minutes.
seed: 0
workdir: outputs
sim:
  camera: {width: 320, height: 288, fx: 252.0, fy: 252.0, depth_scale_m: 0.0001}
  train:
    n_scenes: 16
    frames_per_scene: 50
    n_distractors: [2, 5]
    light_intensity: [0.8, 1.2]
    upright_probability: 0.8
  stages:
    # Captured stages differ from the simulation and from each other in light,
    # object appearance (hue, saturation, specular) and colour temperature;
    # 389 / 415 / 429 frames, the protocol's sizes (docs/architecture.md §7).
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
# Learned models: sized to train in minutes on a 2-core CPU (pad-and-mask batches).
pose:
  detector: {input_scale: 0.5, widths: [16, 32, 48, 64], epochs: 20, batch_size: 8}
  # pose_top_k: the 64 most confident target points vote (rotation chordal mean, translation mean)
  # recrop_points: the re-crop around the first estimate samples 1024 depth points (the net trains on 256)
  model: {crop_size: 64, max_points: 256, recrop_points: 1024, baseline_points: 256, randla_dims: [16, 32, 64], knn: 12, refine_iterations: 2, pose_top_k: 64}
  # The refiner (model correspondences + a point-to-plane solve) trains with the net frozen, on the
  # net's estimates given extra random errors (up to 6 deg, 8 mm).
  # Plain ADD (confidence held at 1) for the first 24 epochs: with the confidence term from
  # the start, the net lowers its confidences instead of learning rotation.
  train: {epochs_predict: 36, epochs_refine: 12, batch_size: 8, lr: 0.002, refine_lr: 0.001, confidence_warmup_epochs: 24, num_threads: 2}
# Self-learning round: fine-tuning 48 + 20 epochs, each stage ending on a moving average of its weights.
round: {finetune_epochs_predict: 48, finetune_epochs_refine: 20, finetune_ema_decay: 0.98}
# Annotation module (stages 1-7): camera poses from SLAM by default; lengths in metres.
annotate: {camera_poses: slam, refine_camera_poses: 0}

# Online phase (selfpose overlay): ICP tracking gates and the registration fall-back.
online:
  icp_distances_m: [0.04, 0.015]
  min_agreement: 0.55
  registration: {attempts: 3}
