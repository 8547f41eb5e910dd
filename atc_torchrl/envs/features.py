"""Feature layout and the fixed normalisation constants shared by the environment and the models.

The authors normalised by per-case constants (longest route, route count), which makes the same feature
mean different things in different sectors (case D, transfer, user sectors). We use fixed constants for
every sector instead (docs/reference/case_studies.md).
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


def denorm_speed(x):
    return SPEED_MIN_KT + x * (SPEED_MAX_KT - SPEED_MIN_KT)
