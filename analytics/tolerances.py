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

#: The grid refinement moves each frame's points by a rigid correction; below this displacement of
#: any contour point (um) the deviation grid is moved to the refined poses to first order (the normal
#: component), above it the grid is computed again at them: the first-order move leaves out the
#: points' slide along the contour, which times a steep deviation gradient (junction erosion,
#: ~160 um/mm at 3,000 shots) is then an error of its own (slide x gradient <= 1.6 um here).
REGRID_SLIDE_UM = 10.0
