"""Dense linear algebra for the tiny matrices of the solver (n = 3, m = 2).

Plain loops compiled by numba: for 2x2 and 3x3 operands a BLAS call costs more
in overhead than the arithmetic, and these run tens of thousands of times per
solve.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a (p, q) @ b (q, r) -> (p, r)."""
    p, q = a.shape
    r = b.shape[1]
    out = np.zeros((p, r))
    for i in range(p):
        for k in range(q):
            aik = a[i, k]
            for j in range(r):
                out[i, j] += aik * b[k, j]
    return out


@njit(cache=True)
def matmul_tn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a.T (q, p) @ b (p, r) -> (q, r), without forming a.T."""
    p, q = a.shape
    r = b.shape[1]
    out = np.zeros((q, r))
    for k in range(p):
        for i in range(q):
            aki = a[k, i]
            for j in range(r):
                out[i, j] += aki * b[k, j]
    return out


@njit(cache=True)
def matvec(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """a (p, q) @ v (q,) -> (p,)."""
    p, q = a.shape
    out = np.zeros(p)
    for i in range(p):
        s = 0.0
        for k in range(q):
            s += a[i, k] * v[k]
        out[i] = s
    return out


@njit(cache=True)
def matvec_t(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """a.T (q, p) @ v (p,) -> (q,)."""
    p, q = a.shape
    out = np.zeros(q)
    for k in range(p):
        vk = v[k]
        for i in range(q):
            out[i] += a[k, i] * vk
    return out


@njit(cache=True)
def quad_form(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    """a.T @ m @ a for m (p, p), a (p, q) -> (q, q)."""
    return matmul_tn(a, matmul(m, a))


@njit(cache=True)
def cholesky(matrix: np.ndarray):
    """Lower Cholesky factor of a symmetric matrix; ok=False if not positive definite."""
    n = matrix.shape[0]
    lower = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            s = matrix[i, j]
            for p in range(j):
                s -= lower[i, p] * lower[j, p]
            if i == j:
                if not s > 0.0:  # also NaN
                    return lower, False
                lower[i, i] = np.sqrt(s)
            else:
                lower[i, j] = s / lower[j, j]
    return lower, True


@njit(cache=True)
def cholesky_solve(lower: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve (L L^T) X = rhs for X; rhs of shape (n, k)."""
    n, cols = rhs.shape
    y = np.empty((n, cols))
    for c in range(cols):
        for i in range(n):
            s = rhs[i, c]
            for p in range(i):
                s -= lower[i, p] * y[p, c]
            y[i, c] = s / lower[i, i]
        for i in range(n - 1, -1, -1):
            s = y[i, c]
            for p in range(i + 1, n):
                s -= lower[p, i] * y[p, c]
            y[i, c] = s / lower[i, i]
    return y
