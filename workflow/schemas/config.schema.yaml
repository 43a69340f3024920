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
  allow_mixed:
    type: boolean
    description: let the report pool runs of different commits or compute records (else it refuses)
    default: false
  # a user's own capture (target user_scene; docs/ingest.md)
  scene:
    type: string
    description: the capture folder (COLMAP images/ + sparse/0, or nerfstudio transforms.json)
  format:
    type: string
    enum: [colmap, nerfstudio]
  instances:
    type: string
    description: folder of instance-id PNGs named like the images
  depths:
    type: string
    description: folder of depth images named like the images (needs depth_scale)
  depth_scale:
    type: number
    description: metres per depth-file unit (0.001 for millimetre PNGs)
  objects:
    type: string
    description: 'JSON naming the instance ids, {"1": "ball", ...}'
  name:
    type: string
    description: the scene's folder under results/user/ (default the capture folder's name)
  train_overrides:
    type: string
    description: 'extra train-stage overrides, space-separated ("train.steps=500")'
    default: ""
