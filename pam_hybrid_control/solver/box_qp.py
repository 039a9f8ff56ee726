"""The box-constrained QP of the backward pass, in closed form for two controls.

    minimise 0.5 x'Hx + g'x  subject to  lower <= x <= upper,   x, g in R^2

with H symmetric (Q_uu + mu I). When H is positive semi-definite the problem
is convex, so its minimiser is the unconstrained one if that lies in the box,
and otherwise the best of the minimisers on the box's four edges (each a
one-dimensional clipped minimum): exact, with no iterations and no arrays. An
indefinite H, or a minimiser at an infinite bound, is a failure (ok=False).

The result also names the free controls (those not held at a bound by a
gradient pushing outwards, as in Tassa, Mansard and Todorov 2014): the
backward pass's feedback acts only through them, and H restricted to them
must be positive definite, else the step fails (the caller regularises more).
"""

from __future__ import annotations

import math

from numba import njit

# Pivots at or below this (relative to the diagonal) count as singular.
SINGULAR = 1e-14


@njit(cache=True, nogil=True)
def _value(h00, h01, h11, g0, g1, x0, x1):
    return g0 * x0 + g1 * x1 + 0.5 * (h00 * x0 * x0 + 2.0 * h01 * x0 * x1 + h11 * x1 * x1)


@njit(cache=True, nogil=True)
def _clip(x, lower, upper):
    return min(max(x, lower), upper)


@njit(cache=True, nogil=True)
def _edge(h_other, h_cross, g_other, fixed, lower, upper):
    """Minimiser over the other control with one control fixed at ``fixed``:
    a convex parabola (a line if its curvature is 0) clipped to the box."""
    slope = g_other + h_cross * fixed
    if h_other > 0.0:
        return _clip(-slope / h_other, lower, upper)
    return lower if slope > 0.0 else upper if slope < 0.0 else _clip(0.0, lower, upper)


@njit(cache=True, nogil=True)
def box_qp_2d(h00, h01, h11, g0, g1, lower0, upper0, lower1, upper1):
    """Minimise the QP above (scalars in, scalars out).

    Returns ``(x0, x1, free0, free1, ok)``: the minimiser, whether each control
    is free, and ok=False if H on the free controls is not positive definite.
    """
    det = h00 * h11 - h01 * h01
    if not (h00 >= 0.0 and h11 >= 0.0 and det >= -SINGULAR * h00 * h11):
        return 0.0, 0.0, False, False, False  # indefinite: not a convex QP
    if h00 > 0.0 and det > SINGULAR * h00 * h11:
        x0 = -(h11 * g0 - h01 * g1) / det
        x1 = -(h00 * g1 - h01 * g0) / det
        if lower0 <= x0 <= upper0 and lower1 <= x1 <= upper1:
            return x0, x1, True, True, True
    # On the boundary: the best of the four edges (the corners are their ends).
    best0, best1, best = 0.0, 0.0, 0.0
    have = False
    for edge in range(4):
        if edge < 2:
            x0 = lower0 if edge == 0 else upper0
            x1 = _edge(h11, h01, g1, x0, lower1, upper1)
        else:
            x1 = lower1 if edge == 2 else upper1
            x0 = _edge(h00, h01, g0, x1, lower0, upper0)
        value = _value(h00, h01, h11, g0, g1, x0, x1)
        if not have or value < best:
            best0, best1, best, have = x0, x1, value, True
    grad0 = g0 + h00 * best0 + h01 * best1
    grad1 = g1 + h01 * best0 + h11 * best1
    # A control whose box has no width is held whatever its gradient.
    free0 = lower0 < upper0 and not ((best0 <= lower0 and grad0 > 0.0)
                                     or (best0 >= upper0 and grad0 < 0.0))
    free1 = lower1 < upper1 and not ((best1 <= lower1 and grad1 > 0.0)
                                     or (best1 >= upper1 and grad1 < 0.0))
    if not (math.isfinite(best0) and math.isfinite(best1)):
        ok = False  # unbounded below along a direction without a finite bound
    elif free0 and free1:
        ok = h00 > 0.0 and det > SINGULAR * h00 * h11
    elif free0:
        ok = h00 > 0.0
    elif free1:
        ok = h11 > 0.0
    else:
        ok = True
    return best0, best1, free0, free1, ok
