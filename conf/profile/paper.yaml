# The paper's study: full axes at 640x480.
name: paper
render:
  width: 640
  height: 480
  samples: 16
  texture_size: 1024
cameras:
  n_train: 200
  n_test: 50
objects: [cup, laptop, book, bluebell]
