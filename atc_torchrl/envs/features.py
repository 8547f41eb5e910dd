"""Feature layout and the fixed normalisation constants shared by the environment and the models.

The authors normalised by per-case constants (longest route, route count), which makes the same feature
mean different things in different sectors (case D, transfer, user sectors). We use fixed constants for
every sector instead (docs/reference/case_studies.md).

Two feature sets (env.features): "paper" (the layout below, the paper's reproduction) and "relative", the
same columns without a route index plus the encounter's geometry in the ownship's frame (envs/relative.py),
which mean the same on every sector.
"""

# Ownship features, ("agents", "observation")[..., i]
OWN_D_GOAL, OWN_SPEED, OWN_ACCEL, OWN_ROUTE, OWN_LOS = range(5)
OWN_FEATURES = 5

# Intruder features, ("agents", "intruders")[..., k, i]
INT_D_GOAL, INT_SPEED, INT_ACCEL, INT_ROUTE, INT_DIST, INT_OWN_D_X, INT_INT_D_X = range(7)
INT_FEATURES = 7

DIST_SCALE_NM = 100.0  # distances (to goal, to intruder, to intersection) are divided by this
SPEED_MIN_KT = 230.0  # TAS of 156 kt CAS at FL250 (the authors' lower normalisation bound)
SPEED_MAX_KT = 492.6  # TAS of 346 kt CAS at FL250 (the authors' upper normalisation bound)
ACCEL_SCALE_KTS = 0.9719  # 0.5 m/s^2 in kt/s: the A320 legacy rate, so accel features are in [-1, 1]
ROUTE_SCALE = 10.0  # route index / 10: the same value means the same route index in every sector
LOS_NM = 3.0  # the ownship's "LOS distance" feature is the constant threshold / DIST_SCALE_NM

# Same-route intruders have no crossing: their "intersection" is the intruder itself, so
# INT_OWN_D_X holds the signed along-route gap (intruder ahead > 0) and INT_INT_D_X holds 0.

# env.features=relative: the paper's columns at the same positions (so the scripted policies read them
# unchanged), but OWN_ROUTE is 1.0 for every aircraft and INT_ROUTE is 1.0 for a same-route or in-trail
# intruder, 0.0 otherwise; then these intruder columns (the ownship's frame: x along its track, y to its left):
(INT_COS, INT_SIN,  # cos, sin of the intruder's track relative to the ownship's (sin > 0: turned left)
 INT_REL_X, INT_REL_Y,  # intruder position - ownship position, in the ownship's frame / DIST_SCALE_NM
 INT_VREL_X, INT_VREL_Y,  # intruder velocity - ownship velocity, in the ownship's frame / VREL_SCALE_KT
 INT_T_OWN_X, INT_T_INT_X,  # each one's time to the shared point (INT_OWN_D_X / v_own, INT_INT_D_X / v_int)
 INT_T_CPA, INT_D_CPA,  # time to the closest approach of the straight-line motions, and the distance there
 ) = range(7, 17)
INT_FEATURES_RELATIVE = 17
VREL_SCALE_KT = SPEED_MAX_KT  # relative velocity components in about [-2, 2]
TIME_SCALE_S = 600.0  # times are divided by this (10 min) ...
TIME_CLIP = 2.0  # ... and clipped to [-2, 2] (20 min: beyond it an encounter is far off either way)
TCPA_CLIP = 2.0  # time to closest approach in [0, 2] (20 min; 0: the pair is already separating)

FEATURE_SETS = {"paper": (OWN_FEATURES, INT_FEATURES), "relative": (OWN_FEATURES, INT_FEATURES_RELATIVE)}

# With an advisory lever on (envs/advisory.py enabled), either set appends these ownship columns (advisory.features)
OWN_ADVICE, OWN_LOCK, OWN_TARGET_GAP = range(OWN_FEATURES, OWN_FEATURES + 3)  # in force -1/0/+1, lock left, target
ADVISORY_FEATURES = 3


def widths(features: str, advisory: bool = False) -> tuple[int, int]:
    """(ownship, intruder) feature widths of a feature set (env.features), with the advisory columns when a
    lever is on (`advisory`: advisory.enabled(env))."""
    own, intr = FEATURE_SETS[features]
    return own + (ADVISORY_FEATURES if advisory else 0), intr


def denorm_speed(x):
    return SPEED_MIN_KT + x * (SPEED_MAX_KT - SPEED_MIN_KT)
