"""Numerical tolerances used across the package, in one place.

Units follow docs/conventions.md: metres, radians, pixels for image quantities.
"""

#: Smallest length treated as non-zero (m); guards divisions by edge lengths, norms.
EPS_LENGTH = 1e-9
#: Smallest area treated as a non-degenerate triangle (m^2).
EPS_AREA = 1e-12
#: Smallest volume treated as a non-degenerate tetrahedron (m^3).
EPS_VOLUME = 1e-18
#: Two vertices closer than this are merged when cleaning a mesh (m).
MERGE_DISTANCE = 1e-7

# --- fit inputs (mcd.stages.inputs)
#: A scene whose largest extent lies outside this range (m) is refused as not in metres: a room measures
#: 1-50 m, the same room in millimetres thousands.
SCENE_EXTENT_RANGE_M = (0.2, 200.0)

# --- camera (mcd.camera)
#: Depths below this are clamped before the perspective division (m); keeps points at or behind the camera finite.
MIN_PROJECT_DEPTH = 1e-3
#: Undistortion iterates until the reprojection error is below this (pixels).
UNDISTORT_TOL_PX = 1e-6
#: Largest |R R^T - I| and |det R - 1| accepted for a stored rigid transform (mcd.io).
RIGID_TRANSFORM_TOL = 1e-5
#: A PROX cam2world whose rotation block misses RIGID_TRANSFORM_TOL by no more than this (files
#: rounded to 4 decimals miss it by up to ~3e-4) is re-orthonormalised with a warning, not refused.
CAM2WORLD_REPAIR_TOL = 1e-3
#: A frame gap within this of a whole number of frame periods is that number (Sequence.frame_gaps).
FRAME_GAP_SNAP = 0.25
#: PROX-E semantic labels reach a scene vertex from the nearest labelled vertex within this (m).
SEMANTICS_TRANSFER_DIST = 0.02

# --- geometry (mcd.geometry)
#: ARAP stops when the relative energy decrease of one local-global iteration falls below this.
ARAP_ENERGY_RTOL = 1e-5

# --- Stage 2 raycast contacts (mcd.stages.raycast_contacts)
#: Body-surface crossings within this distance (m) in front of a contact vertex belong to the vertex itself.
RAYCAST_BODY_LAYER_TOL = 1e-2
#: Body-surface crossings of one ray closer than this (m) are one crossing (a ray through a shared edge).
RAYCAST_DUPLICATE_HIT_TOL = 1e-4

# --- elastic soft parts (mcd.elastic)
#: A contact solve ends when no surface node of a soft part lies deeper than this inside the body (m).
ELASTIC_CONTACT_TOL = 1e-3
#: Surface nodes this close to the body (m) are linearised as potential contacts.
ELASTIC_CONTACT_REACH = 0.02
#: A body deep in a soft part's rest surface is lowered onto it in steps of at most this (m).
ELASTIC_CONTACT_STEP = 0.02

# --- synthetic ground truth (synth.physics)
#: Body and scene vertices closer than this (m) are labelled in contact (issue 3: 1 cm).
CONTACT_DISTANCE = 0.01
#: A settled frame's summed contact normal force must match the body weight within this fraction.
SIM_FORCE_RATIO_TOL = 0.05
#: A settled frame's fastest flex vertex and the body move slower than this (m/s).
SIM_MAX_SPEED = 0.01
#: The body penetrates the deformed scene by at most this (m) at the 99th percentile of penetrating vertices.
SIM_PENETRATION_P99 = 0.01
#: A converged ground-truth resolution moves the deformed region surface, against its next finer level, by at
#: most this fraction of the region's mean displacement (synth.physics.convergence) ...
GT_CONVERGENCE_REL = 0.05
#: ... and by at most this mean distance (m).
GT_CONVERGENCE_ABS = 0.002
#: A balanced frame: the contacts' horizontal torque about the centre of mass, over the weight, is at most this (m)
#: (what the slide joint holds instead of the body's balance) ...
SIM_BALANCE_TORQUE_ARM = 0.05
#: ... and their horizontal force at most this fraction of the weight.
SIM_BALANCE_HORIZONTAL_FORCE = 0.1
#: Mean distance (m) allowed between the skin (gluteus, thighs, back, soles) and the collision proxy.
PROXY_MEAN_DISTANCE = 0.01

# --- synthetic scenes (synth.scenes, synth.physics.mjcf)
#: At rest, the flex surface read from MuJoCo matches the rest scene mesh within this (m).
SCENE_REST_MATCH = 1e-6

# --- accuracy regression in CI (validation.regress, validation/baselines/*.json)
#: Relative tolerance of a regression metric (of 100 - value for the non-collision score): with 5 %,
#: a 10 % worsening of any headline metric fails while run-to-run float noise passes.
REGRESS_REL_TOL = 0.05
#: Absolute floors of the tolerance, for values near zero: mm metrics, percentage points, rates in [0, 1].
REGRESS_ABS_TOL_MM = 0.1
REGRESS_ABS_TOL_PCT = 0.02
REGRESS_ABS_TOL_RATE = 0.005
