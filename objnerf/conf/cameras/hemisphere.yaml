defaults: [hemisphere_schema, _self_]
radius: 0.6            # metres from the scene centre (the paper: 0.6 and 1.1)
n_train: 100
n_test: 50
min_elevation_deg: 15  # keeps cameras above the table's edge
max_elevation_deg: 85
fov_x_deg: 60
