$schema: "https://json-schema.org/draft/2020-12/schema"
description: >
  The workflow's own config (`--config key=value`). What to study lives in objnerf/conf/profile/NAME.yaml;
  here only which profile and where the results go. Unknown keys are errors, so a typo
  (`profle=paper`) stops the run before any job instead of quietly running the default.
type: object
additionalProperties: false
properties:
  profile:
    type: string
    description: a profile of objnerf/conf/profile (checked against that folder by objnerf.workflow)
    default: smoke
  results:
    type: string
    description: the results folder
    default: results
  resources:
    type: string
    description: the measured resources of each profile's jobs (mem_mb, runtime, cpus_per_task; objnerf/job_resources.py), a path relative to the repository or absolute
    default: objnerf/conf/resources.yaml
  train_batch:
    type: integer
    minimum: 1
    description: >-
      training runs of one dataset and split that one job trains, one after another in one process
      (objnerf.train.batch): a process's start, about 1.3 s, is paid once a job; 1 gives a job a run
    default: 4
  allow_mixed:
    type: boolean
    description: let the report pool runs of different commits or compute records (else it refuses)
    default: false
  # a user's own capture (target user_scene; docs/ingest.md)
  scene:
    type: string
    description: the capture folder (COLMAP images/ + sparse/0, nerfstudio or Instant-NGP transforms.json, or NeRF's Blender layout)
  format:
    type: string
    enum: [colmap, nerfstudio, blender]
  instances:
    type: string
    description: folder of instance-id PNGs named like the images, or alpha (the images' alpha channel is one object's mask)
  background:
    type: string
    description: 'instances=alpha: the colour under transparent pixels, "R,G,B" in 0..1 (default 0,0,0) or random'
  drop_missing:
    type: boolean
    description: drop the frames whose image, mask or depth file is missing (listed in the ingest's report.json)
    default: false
  depths:
    type: string
    description: folder of depth images named like the images (needs depth_scale)
  depth_scale:
    type: number
    description: metres per depth-file unit (0.001 for millimetre PNGs)
  objects:
    type: string
    description: 'JSON naming the instance ids, {"1": "ball", ...}, each with a box where wanted: {"1": {"name": "ball", "aabb": [[x0, y0, z0], [x1, y1, z1]]}}'
  name:
    type: string
    description: the scene's folder under results/user/ (default the capture folder's name)
  train_overrides:
    type: string
    description: 'extra train-stage overrides, space-separated ("train.steps=500")'
    default: ""
