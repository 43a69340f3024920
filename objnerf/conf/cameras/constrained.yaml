defaults: [constrained_schema, _self_]
n_train: 100
n_test: 50
distance: 0.75          # metres from the diorama centre, horizontally
azimuth_range_deg: 70   # the path sweeps +-35 degrees in front of the table
height_min: 0.2         # metres above the table top
height_max: 0.45
look_jitter: 0.03       # metres: the look-at point wanders like a hand-held camera
fov_x_deg: 60
