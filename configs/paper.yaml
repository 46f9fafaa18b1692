# The paper's scale (DESIGN.md §7): stages of 389, 415 and 429 frames; meant for a GPU.
seed: 0
workdir: outputs/paper
sim:
  camera: {width: 320, height: 288, fx: 252.0, fy: 252.0, depth_scale_m: 0.0001}
  train: {n_scenes: 40, frames_per_scene: 50, n_distractors: [2, 6]}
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
