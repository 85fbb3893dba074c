"""Exact geometric predicates: float64 with an error-bound filter, exact rationals behind it.

The orientation of three points is the sign of a 2x2 determinant. In float64 it is almost
always right; it can only be wrong when the determinant is smaller than the rounding error
of computing it. Shewchuk's bound (Adaptive Precision Floating-Point Arithmetic and Fast Robust
Geometric Predicates, 1997, "orient2d" stage A) says exactly when: |det| > (3 + 16e) e * detsum,
with e = 2^-53 and detsum the sum of the magnitudes of the two products. Past the bound the float
sign is certain; inside it we recompute with `fractions.Fraction`, which is exact for every
finite double.
"""

from __future__ import annotations

from fractions import Fraction

from numba import njit

UNCERTAIN = 2  # the filter's answer when float64 cannot decide the sign
_UNIT_ROUNDOFF = 2.0**-53
ORIENT_ERROR_BOUND = (3.0 + 16.0 * _UNIT_ROUNDOFF) * _UNIT_ROUNDOFF

Point = tuple[float, float]


@njit(cache=True, nogil=True)
def orient_filtered(ax: float, ay: float, bx: float, by: float, cx: float, cy: float) -> int:
    """+1 if a, b, c turn counter-clockwise, -1 if clockwise, 0 if collinear, or UNCERTAIN."""
    left = (ax - cx) * (by - cy)
    right = (ay - cy) * (bx - cx)
    det = left - right
    bound = ORIENT_ERROR_BOUND * (abs(left) + abs(right))
    if det > bound:
        return 1
    if -det > bound:
        return -1
    if bound == 0.0:
        return 0  # both products are exactly zero: a, b, c share a coordinate line
    return UNCERTAIN


def orient_exact(a: Point, b: Point, c: Point) -> int:
    ax, ay, bx, by, cx, cy = (Fraction(v) for v in (*a, *b, *c))
    det = (ax - cx) * (by - cy) - (ay - cy) * (bx - cx)
    return (det > 0) - (det < 0)


def orientation(a: Point, b: Point, c: Point) -> int:
    """The exact orientation of a, b, c: +1 counter-clockwise, -1 clockwise, 0 collinear."""
    sign = orient_filtered(a[0], a[1], b[0], b[1], c[0], c[1])
    return orient_exact(a, b, c) if sign == UNCERTAIN else int(sign)


def segments_cross(a: Point, b: Point, c: Point, d: Point) -> bool:
    """True when segments ab and cd cross properly: at one point inside both (touching at an
    endpoint or lying collinear is not crossing)."""
    return (
        orientation(a, b, c) * orientation(a, b, d) < 0
        and orientation(c, d, a) * orientation(c, d, b) < 0
    )
