# config.yaml as hew fit wrote it before the component configs: every setting flat
# (hew.fit.loop at commit 003f651, FitConfig(...).to_json()).
mode: jw
steps: 300
views_per_step: 4
views: 48
resolution: 128
lr_j: 0.004
lr_w: 0.005
lr_centroid: 0.005
lr_offsets: 0.001
silhouette: 1.0
normal: 0.5
depth: 0.0
landmark: 20.0
contour: 0.0
contour_refresh: 300
symmetry: 0.0
symmetrize: true
chamfer: 0.5
chamfer_samples: 3000
penetration: 1.0
elevation_range:
- -10.0
- 30.0
azimuth_range:
- -180.0
- 180.0
fov: 35.0
decay_start: 0.7
seed: 0
device: null
detect_landmarks: true
landmark_2d: 1.0
