# config.yaml as hew generate wrote it before the component configs: every setting flat
# (hew.generate.config at commit 003f651, GenerateConfig.from_preset("quick", ...).to_dict()).
prompt: a goblin
negative_prompt: null
template: makehuman
stage: generate
parts: null
preset: quick
steps: 3000
geometry_until: 1.0
texture_from: 0.5
mode: s
lr_j: 0.02
lr_w: 0.015
lr_centroid: 0.0
lr_offsets: 0.0005
sds: 1.0
landmark: 150.0
contour: 250.0
contour_refresh: 300
symmetrize: false
resolution: 512
views_per_step: 1
normal_probability: 0.5
albedo: 0.8
ambient: 0.3
texture_ambient: 0.5
background: 1.0
azimuth_range:
- -180.0
- 180.0
elevation_range:
- -10.0
- 35.0
fov_range:
- 35.0
- 40.0
distance_range:
- 1.0
- 1.2
target_jitter: 0.02
light_angle: 45.0
texture_size: null
lr_texture: 0.01
texture_init: gray
sds_config:
  guidance_scale: 50.0
models:
  base: /m/base
  vae: null
preview_every: 250
preview_resolution: 256
checkpoint_every: 500
keep_checkpoints: 2
turntable: true
turntable_frames: 36
turntable_resolution: 256
seed: 0
device: null
profile: false
