# Tests: seconds, not minutes.
seed: 0
workdir: outputs/tiny
sim:
  camera: {width: 160, height: 144, fx: 126.0, fy: 126.0, depth_scale_m: 0.0001}
  train: {n_scenes: 2, frames_per_scene: 6, n_distractors: [1, 2]}
  physics_steps: 400
  stages:
    - {name: stage1, n_frames: 12, seed: 1, appearance: {light_intensity: 0.6, hue_shift_deg: 8.0}}
    - {name: stage2, n_frames: 12, seed: 2, appearance: {light_intensity: 1.4, hue_shift_deg: -6.0}}
