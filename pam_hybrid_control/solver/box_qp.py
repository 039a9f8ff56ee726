"""The box-constrained QP of the backward pass (Tassa, Mansard and Todorov 2014, Alg. 1).

    minimise 0.5 x'Hx + g'x  subject to  lower <= x <= upper

by projected Newton steps: the controls held at a bound with the gradient
pushing outwards are clamped, the others take a Newton step on their block
of H, and an Armijo search along the projected arc accepts it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from pam_hybrid_control.solver.linalg import cholesky, cholesky_solve, matvec


@njit(cache=True)
def _masked(hessian: np.ndarray, free: np.ndarray) -> np.ndarray:
    """H restricted to the free set, padded with identity rows/columns for the
    clamped controls, so that one full-size factorisation serves the subset."""
    n = hessian.shape[0]
    out = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            if free[i] and free[j]:
                out[i, j] = hessian[i, j]
        if not free[i]:
            out[i, i] = 1.0
    return out


@njit(cache=True)
def _clamped_set(x, grad, lower, upper):
    n = x.shape[0]
    clamped = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        clamped[i] = (x[i] <= lower[i] and grad[i] > 0.0) or (x[i] >= upper[i] and grad[i] < 0.0)
    return clamped


@njit(cache=True)
def _qp_value(hessian, gradient, x):
    return x @ gradient + 0.5 * x @ matvec(hessian, x)


@njit(cache=True)
def box_qp(hessian: np.ndarray, gradient: np.ndarray, lower: np.ndarray,
           upper: np.ndarray, x_init: np.ndarray, max_iter: int = 100):
    """Minimise 0.5 x'Hx + g'x subject to lower <= x <= upper from ``x_init``.

    Returns ``(x, free, chol, ok)``: the minimiser, a boolean mask of the
    controls not held at a bound, the Cholesky factor of H on the free set
    (identity on the clamped rows), and ok=False if that block is not positive
    definite.
    """
    n = gradient.shape[0]
    x = np.minimum(np.maximum(x_init, lower), upper)
    value = _qp_value(hessian, gradient, x)
    factored = np.zeros(n, dtype=np.bool_)  # the free set `chol` belongs to
    chol = np.eye(n)
    have_factor = False
    for _ in range(max_iter):
        grad = gradient + matvec(hessian, x)
        clamped = _clamped_set(x, grad, lower, upper)
        free = ~clamped
        if not free.any():
            break
        if not have_factor or (free != factored).any():
            chol, ok = cholesky(_masked(hessian, free))
            if not ok:
                return x, free, chol, False
            factored, have_factor = free, True
        if np.sqrt(np.sum((grad * free) ** 2)) < 1e-10:
            break
        # Newton step on the free set, clamped controls held where they are.
        grad_clamped = (gradient + matvec(hessian, x * clamped)) * free
        newton = cholesky_solve(chol, grad_clamped.reshape(n, 1))[:, 0]
        search = (-newton - x) * free
        descent = search @ grad
        if descent >= -1e-15:
            break
        step = 1.0
        candidate = np.minimum(np.maximum(x + search, lower), upper)
        cand_value = _qp_value(hessian, gradient, candidate)
        while (cand_value - value) / (step * descent) < 0.1 and step > 1e-20:
            step *= 0.6
            candidate = np.minimum(np.maximum(x + step * search, lower), upper)
            cand_value = _qp_value(hessian, gradient, candidate)
        improvement = value - cand_value
        x, value = candidate, cand_value
        if improvement < 1e-12 * (abs(value) + 1e-30):
            break
    # Free set and factor at the solution: the feedback gains need them.
    free = ~_clamped_set(x, gradient + matvec(hessian, x), lower, upper)
    if have_factor and not (free != factored).any():
        return x, free, chol, True
    chol, ok = cholesky(_masked(hessian, free))
    return x, free, chol, ok
