# One needle insertion plan (y0, theta, bevel, d) in the tissue slice (frame "tissue", y-z
# plane, x = 0; material/reference frame).
#
# The needle enters the tissue at the point (y = y0, z = entry z of the scene), initially
# pointing at angle theta measured from +z toward +y (unit direction (sin theta, cos theta) in
# [y, z]), with the bevel held in one of two orientations, and is pushed in by a length d.

# Bevel orientation constants. A right bevel (0 deg) turns the needle toward decreasing angle,
# a left bevel (180 deg) toward increasing angle.
uint8 BEVEL_RIGHT=0
uint8 BEVEL_LEFT=1

# Insertion location along the lateral axis y [m].
float64 y0
# Insertion angle [rad], measured from +z toward +y.
float64 theta
# Bevel orientation: BEVEL_RIGHT or BEVEL_LEFT.
uint8 bevel
# Insertion depth: length of needle pushed into the tissue [m].
float64 d
