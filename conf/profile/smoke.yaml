# The default workflow profile: every experiment with reduced axes, resolution and steps, so the
# whole DAG runs on 2 cores in minutes. Values here override the stage configs in conf/.
name: smoke
render:
  width: 160
  height: 120
  samples: 4
  texture_size: 512
cameras:
  n_train: 10
  n_test: 4
objects: [cup]
