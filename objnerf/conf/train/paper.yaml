# The paper's loss exactly: L_rgb + w_depth L_depth, without our surface-colour and positive-opacity terms.
defaults: [default, _self_]
surface_colour_weight: 0.0
positive_opacity_weight: 0.0
