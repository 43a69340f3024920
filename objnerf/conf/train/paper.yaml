# The paper's method: its loss (L_rgb + w_depth L_depth), none of our terms, and, where the paper's
# text is silent, what Instant-NGP trains, since the paper extended Instant-NGP's code
# (docs/train.md, "The paper's method and Instant-NGP").
defaults: [default, _self_]
surface_colour_weight: 0.0
positive_opacity_weight: 0.0
rgb_loss: huber                    # Instant-NGP's configs/nerf/base.json
density_unit: box                  # Instant-NGP's sigma is per unit of its scene cube, not per metre
lr_end_fraction: 1.0               # Instant-NGP decays its rate from step 20000: constant over 2000 steps
coarse_samples_per_diagonal: null  # ours, off: Instant-NGP marches at one step size throughout
medium_samples_per_diagonal: null
