"""Numerical tolerances, in one place. Units are in the names."""

#: Segments of a ``bore-profile/1`` must join within this distance (the data contract).
CONTINUITY_MM = 1e-6

#: Below this area the contour is considered degenerate.
MIN_CONTOUR_AREA_MM2 = 1e-6

#: Two design arc centres closer than this cannot define the roll (eq. 16-18); the rail
#: apexes are used instead.
MIN_CENTRE_SEPARATION_MM = 1.0

#: A parabola whose curvature |a| (1/mm) is below this has no trustworthy vertex along the rail.
MIN_PARABOLA_CURVATURE_PER_MM = 1e-5

#: Smallest number of points accepted for a circle or parabola fit of one rail in one frame.
MIN_FIT_POINTS = 8

#: Condition number above which a batched least-squares normal matrix is treated as singular.
MAX_CONDITION = 1e12
