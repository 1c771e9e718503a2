# Bounds of the plan parameters a planner may choose from.
#
# All fields zero (the message's default) means "use the scene's own limits". Otherwise every
# field is used as given and must satisfy y_min < y_max, theta_min < theta_max and d_max > 0
# (else the planner answers INVALID_LIMITS or INVALID_D_MAX).

# Lowest insertion location y0 [m].
float64 y_min
# Highest insertion location y0 [m].
float64 y_max
# Lowest insertion angle theta [rad] (from +z toward +y).
float64 theta_min
# Highest insertion angle theta [rad].
float64 theta_max
# Longest insertion depth d [m].
float64 d_max
