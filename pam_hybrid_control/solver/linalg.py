"""Packed storage of one step's derivatives, and its conversions.

The solver's kernels are unrolled for n = 3 states and m = 2 controls: scalar
arithmetic on 3x3 and 2x2 blocks, no temporaries, no library calls. A step's
linearisation is one row of a ``(N + 1, ROW)`` float array (row N: the final
cost), written by the problem and read by the backward pass:

    A   dynamics Jacobian df/dx (3, 3), row-major          [DYN_A, DYN_A + 9)
    B   dynamics Jacobian df/du (3, 2), row-major          [DYN_B, DYN_B + 6)
    g   cost gradient in z = (x, u) (5,)                   [GRAD,  GRAD + 5)
    H   cost Hessian in z, upper triangle row-major (15,)  [HESS,  HESS + 15)

so that l_x = g[:3], l_u = g[3:], l_xx = H[:3, :3], l_uu = H[3:, 3:],
l_ux = H[3:, :3].
"""

from __future__ import annotations

import numpy as np
from numba import njit

N_STATE = 3
N_INPUT = 2
N_Z = N_STATE + N_INPUT
DYN_A = 0
DYN_B = DYN_A + N_STATE * N_STATE
GRAD = DYN_B + N_STATE * N_INPUT
HESS = GRAD + N_Z
ROW = HESS + N_Z * (N_Z + 1) // 2


@njit(cache=True, nogil=True, inline="always")
def hess_index(i: int, j: int) -> int:
    """Column of H[i, j] (either order) in a packed row."""
    if i > j:
        i, j = j, i
    return HESS + i * N_Z - i * (i - 1) // 2 + (j - i)


def pack(a: np.ndarray, b: np.ndarray, grad: np.ndarray, hess: np.ndarray) -> np.ndarray:
    """Rows (N, ROW) from A (N, 3, 3), B (N, 3, 2), g (N, 5) and H (N, 5, 5)."""
    rows = np.zeros((a.shape[0], ROW))
    rows[:, DYN_A:DYN_B] = a.reshape(-1, N_STATE * N_STATE)
    rows[:, DYN_B:GRAD] = b.reshape(-1, N_STATE * N_INPUT)
    rows[:, GRAD:HESS] = grad
    upper = np.triu_indices(N_Z)
    rows[:, HESS:] = hess[:, upper[0], upper[1]]
    return rows


def unpack(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A (N, 3, 3), B (N, 3, 2), g (N, 5), H (N, 5, 5)) of packed rows (N, ROW)."""
    count = rows.shape[0]
    a = rows[:, DYN_A:DYN_B].reshape(count, N_STATE, N_STATE).copy()
    b = rows[:, DYN_B:GRAD].reshape(count, N_STATE, N_INPUT).copy()
    grad = rows[:, GRAD:HESS].copy()
    hess = np.zeros((count, N_Z, N_Z))
    upper = np.triu_indices(N_Z)
    hess[:, upper[0], upper[1]] = rows[:, HESS:]
    hess[:, upper[1], upper[0]] = rows[:, HESS:]
    return a, b, grad, hess
