$schema: "https://json-schema.org/draft/2020-12/schema"
description: >
  The workflow's own config (`--config key=value`). What to study lives in conf/profile/NAME.yaml;
  here only which profile and where the results go. Unknown keys are errors, so a typo
  (`profle=paper`) stops the run before any job instead of quietly running the default.
type: object
additionalProperties: false
properties:
  profile:
    type: string
    description: a profile of conf/profile (checked against that folder by objnerf.workflow)
    default: smoke
  results:
    type: string
    description: the results folder
    default: results
