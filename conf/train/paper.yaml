# The paper's loss exactly: L_rgb + w_depth L_depth, without our surface-colour term.
defaults: [default, _self_]
surface_colour_weight: 0.0
