defaults: [sfm_schema, _self_]
features: orb            # orb (ORB-SLAM3's features, spread as it spreads them: objnerf/poses/orb.py) | sift
matcher: auto            # auto: sequential for the constrained path, exhaustive otherwise
max_features: 4096       # SIFT
sequential_overlap: 10
threads: 0

# ORB front end (objnerf/poses/orb.py), after ORB-SLAM
orb_features: 1500       # ORB-SLAM uses 1000 to 2000 at 640x480; brute-force matching grows with the square
orb_cell_px: 40          # 8 x 6 cells at 320x240 (ORB-SLAM: 30-pixel cells), each with 1/48 of the budget
orb_fast_threshold: 7    # ORB-SLAM's lower threshold: every corner over it is a candidate, the grid keeps the best
orb_ratio: 0.8           # Lowe's value, with a mutual nearest-neighbour check on top
guided_matching: false   # SIFT only (COLMAP's matcher): no better here (ATE 0.195 vs 0.193 cm), 1.8x slower

# geometric verification and mapping
verify_max_error_px: 4.0       # COLMAP's default
init_min_tri_angle_deg: 8.0    # COLMAP's 16 found no initial pair on a 30-view 320x240 sweep
mapping_attempts: 5            # seeds tried until a model passes the check below

# The quality check: no ground truth, only what SfM itself knows (objnerf/poses/quality.py); a
# model that fails is rejected and mapping runs again with the next seed. Figures measured on the
# constrained diorama at 320x240 (30 and 60 views, ideal and realistic camera). "Wrong": the
# models the old ORB front end built 2 runs in 10 on 30 views (every image registered, ATE 59 cm).
min_registered_fraction: 0.9   # right models register every image here; below this part of the sweep broke off
max_reprojection_error_px: 1.5 # right: 0.57 (SIFT) to 0.92 px (ORB); wrong: 1.15. A bound on gross failure only
min_mean_track_length: 3.0     # right: 6.6 to 12 images a point; below 3, points seen by 2 images hold it together
max_step_ratio: 2.0            # largest step per frame / median: right 1.2 to 1.26 in every model here; wrong 3.6
max_detour_ratio: 0.5          # a camera off where its neighbours put it, in median steps: right 0.12 to 0.2; wrong 0.72 to 0.84

# test images are localised in the model (2D-3D matches, RANSAC, refinement), never mapped
test_match_images: 20          # evenly spaced training images matched with each test image (0: all; here
                               # all 60 gave test ATE 0.15/0.21 cm for SIFT/ORB against 0.16/0.24, 1.3x slower)
test_max_error_px: 4.0         # RANSAC threshold, as verification's
test_min_inliers: 30           # COLMAP's own minimum to register an image (abs_pose_min_num_inliers)
test_min_inlier_ratio: 0.25    # COLMAP's abs_pose_min_inlier_ratio
