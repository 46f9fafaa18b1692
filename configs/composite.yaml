# `selfpose synth --config configs/composite.yaml --backgrounds CAPTURE --out DATASET`:
# the captured stages composited into a real RGB-D capture (here sized for the 500 frames of
# ../shared/data/7scenes_kitchen_raw_500_999). Sections left out take the code's defaults;
# the training scenes are default.yaml's.
seed: 0
workdir: outputs/composite
sim:
  camera: {width: 320, height: 288, fx: 252.0, fy: 252.0, depth_scale_m: 0.0001}  # training scenes only
  train:
    n_scenes: 16
    frames_per_scene: 50
    n_distractors: [2, 5]
    light_intensity: [0.8, 1.2]
    upright_probability: 0.8
  composite:
    downscale: 2          # 640x480 -> 320x240, K scaled
    # The robot at half size (0.305 x 0.292 x 0.125 m, diameter 0.401 m) fits the kitchen
    # table with room to walk around it; models_info.json is written at that size.
    object_scale: 0.5
    fit_noise: true       # axial_base_m fitted to the real depth on the table, recorded in composite.json
    # Only 500 real frames: the stages overlap (see composite.json's source frames). They
    # differ in start, direction, object placement (drawn per seed, away from the earlier
    # stages' placements), light level (exposure of the whole image) and object appearance.
    stages:
      - name: stage1      # capture frames 500..888, forward
        first_frame: 0
        n_frames: 389
        seed: 1
        exposure: 0.7
        appearance: {light_intensity: 0.55, hue_shift_deg: 8.0, saturation: 0.8, specular: 0.3, color_temperature_shift: 0.3, rgb_noise: 0.02}
      - name: stage2      # capture frames 585..999, forward
        first_frame: 85
        n_frames: 415
        seed: 2
        exposure: 1.3
        appearance: {light_intensity: 1.5, hue_shift_deg: -6.0, saturation: 1.2, specular: 0.5, color_temperature_shift: -0.3, rgb_noise: 0.015}
      - name: stage3      # capture frames 999..571, backwards
        first_frame: 499
        n_frames: 429
        reverse: true
        seed: 3
        exposure: 1.0
        appearance: {light_intensity: 0.8, hue_shift_deg: 12.0, saturation: 0.9, specular: 0.2, color_temperature_shift: 0.5, rgb_noise: 0.025}
