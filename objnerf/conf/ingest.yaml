# python -m objnerf.ingest format=nerfstudio|colmap|blender source=PATH out_dir=D instances=DIR|alpha \
#     [depths=DIR depth_scale=0.001] [objects=FILE.json]
defaults:
  - ingest_schema
  - stage_defaults
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

format: ???
source: ???
out_dir: ???
instances: ???
depths: null
depth_scale: null    # required with depths=; nerfstudio's own depth_file_path defaults to its 0.001
objects: null
test_every: 8        # frames 0, 8, 16, ... (sorted by name) are held out, as nerfstudio and mip-NeRF 360 do
test_list: null      # or a text file naming the held-out images (nerfstudio's test_filenames also count)
background: [0, 0, 0]  # instances=alpha: the colour under a transparent pixel ([R, G, B] in 0..1), or random
drop_missing: false  # true: drop the frames whose image, mask or depth file is missing (listed in report.json)
metric: true         # scale the world to the depth maps when structure from motion left it unitless
seed: 0
