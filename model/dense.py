"""Cholesky factor and solves by LAPACK's dpotrf and dpotrs called directly.

These are the routines ``scipy.linalg.cho_factor`` and ``cho_solve`` call, with the same
arguments (upper triangle, the other one left as it was), so the results are bit for bit
theirs. The argument checks of those wrappers are skipped; for the core's 100 x 100 matrices
the checks cost about as much as a solve. The factor is the pair ``(c, lower)`` that scipy uses,
so either function accepts the other's factor.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lapack

Array = NDArray[np.float64]


def cholesky(a: Array) -> tuple[Array, bool]:
    """The Cholesky factor of the symmetric positive definite ``a`` (n, n), as
    ``scipy.linalg.cho_factor(a)`` gives it. Raises ``numpy.linalg.LinAlgError`` when ``a``
    is not positive definite (LAPACK's info > 0: that leading minor is not)."""
    c, info = lapack.dpotrf(a, lower=False, clean=False, overwrite_a=False)
    if info != 0:
        raise np.linalg.LinAlgError(f"{info}-th leading minor not positive definite" if info > 0
                                    else f"dpotrf: illegal value in argument {-info}")
    return c, False


def cho_solve(factor: tuple[Array, bool], b: Array) -> Array:
    """x = A^-1 b from ``factor`` = :func:`cholesky` (A), for ``b`` (n,) or (n, k)."""
    x, info = lapack.dpotrs(factor[0], b, lower=factor[1])
    if info != 0:
        raise np.linalg.LinAlgError(f"dpotrs: illegal value in argument {-info}")
    return x


def eigh_generalized(a: Array, b: Array) -> tuple[Array, Array]:
    """Eigenvalues (ascending, (n,)) and b-normalised eigenvectors (n, n) of a x = lam b x for
    symmetric ``a`` and symmetric positive definite ``b`` (n, n): LAPACK's dsygvd on the lower
    triangles, as ``scipy.linalg.eigh(a, b)`` calls it. Raises ``numpy.linalg.LinAlgError``
    when b is not positive definite or the solver fails."""
    w, v, info = lapack.dsygvd(a, b, itype=1, jobz="V", uplo="L")
    if info != 0:
        raise np.linalg.LinAlgError(f"dsygvd: info = {info} (b not positive definite, or no convergence)")
    return w, v
