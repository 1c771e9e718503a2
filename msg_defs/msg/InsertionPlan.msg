# One needle insertion plan (y0, theta, bevel, d, flip_depths) in the tissue slice, with the
# problem it was planned for (target, obstacles, tolerances) so that whoever executes it can
# check it.
#
# Frame "tissue" (header.frame_id; the slice is the y-z plane, x = 0; material/reference
# configuration). The needle enters at (y = y0, z = the scene's entry line z0), initially
# pointing at angle theta measured from +z toward +y (unit direction (sin theta, cos theta) in
# [y, z]; in REP 103 terms a rotation of -theta about +x), with the bevel held in one of two
# orientations, and is pushed in by a length d.

# Bevel orientation constants (the same numbers as PlanInsertion's bevel_choice).
# A right bevel (0 deg) turns the needle toward decreasing angle, a left bevel (180 deg)
# toward increasing angle. BEVEL_UNSET (0) is never a valid plan.
uint8 BEVEL_UNSET=0
uint8 BEVEL_RIGHT=1
uint8 BEVEL_LEFT=2

# Fidelity constants (same table as PlanInsertion.srv; FIDELITY_DEFAULT = not stated).
uint8 FIDELITY_DEFAULT=0
uint8 FIDELITY_FAST=1
uint8 FIDELITY_BALANCED=2
uint8 FIDELITY_ACCURATE=3
uint8 FIDELITY_REFERENCE=4
uint8 FIDELITY_AUTO=5
uint8 FIDELITY_KINEMATIC=6

# stamp: when the plan was made; frame_id: "tissue".
std_msgs/Header header
# Insertion location along the lateral axis y [m].
float64 y0
# Insertion angle [rad], measured from +z toward +y.
float64 theta
# Bevel orientation at the start of the insertion: BEVEL_RIGHT or BEVEL_LEFT.
uint8 bevel
# Insertion depth: length of needle pushed into the tissue [m].
float64 d
# Insertion depths [m] at which the bevel is rotated by 180 deg, strictly increasing and
# inside (0, d); empty = the bevel is held all the way (the paper's plan). Between
# flip_depths[i-1] and flip_depths[i] the bevel is the starting one flipped i times. A list
# that is not strictly increasing, leaves (0, d) or holds NaN is refused (INVALID_PLAN /
# INVALID_REQUEST, naming plan.flip_depths[i]).
float64[] flip_depths

# ---- The problem the plan was made for (all zero/empty on a bare plan: then an executor
# ---- uses its scene's target and obstacles).
# Target point (x = 0, y, z) [m], material frame.
geometry_msgs/Point target
# Obstacles the plan keeps obstacle_clearance away from (x ignored) [m].
geometry_msgs/Polygon[] obstacles
# Tip-to-target tolerance the plan was checked against [m]; 0 = bare plan (no problem).
float64 target_tolerance
# Needle-to-obstacle clearance the plan was checked against [m].
float64 obstacle_clearance
# Fidelity of the simulation that verified the plan (FIDELITY_*, never AUTO: the level auto
# resolved to); FIDELITY_DEFAULT = not stated.
uint8 fidelity
