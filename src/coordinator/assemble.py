"""Assembling the cost matrix C from the cost rows the camera nodes published (SPEC §10 step 4)."""

from __future__ import annotations

import numpy as np

from camsel.errors import InputError


def assemble_cost_matrix(rows: np.ndarray, reported: np.ndarray) -> tuple[np.ndarray, int]:
    """Build the symmetric cost matrix C (N, N) from per-camera rows.

    `rows` (N, N): row j is camera j's published cost row c(j, ·) (content of unreported rows is
    ignored, so it may be anything, e.g. NaN); `reported` (N,) bool: which rows arrived before the
    deadline. For j < k: C[j,k] = C[k,j] = rows[j,k] if j reported, else rows[k,j] if k reported,
    else 0 (the missing camera scores zero with everyone). The diagonal is 0.
    Returns (C float64 (N, N), disagreements) where disagreements counts the pairs j < k with both
    rows reported and rows[j,k] != rows[k,j] exactly (cameras should compute bit-identical costs).
    Reported rows are assumed already validated by the receiver (finite, ≥ 0).
    """
    rows = np.asarray(rows, dtype=np.float64)
    reported = np.asarray(reported, dtype=bool)
    if rows.ndim != 2 or rows.shape[0] != rows.shape[1]:
        raise InputError(f"cost rows must form a square N×N array, got shape {rows.shape}")
    n = rows.shape[0]
    if reported.shape != (n,):
        raise InputError(f"reported must have shape ({n},), got {reported.shape}")
    upper = np.triu(np.ones((n, n), dtype=bool), 1)
    # C[j,k] for j < k: row j's own value if it reported, else k's view of the pair, else 0.
    U = np.where(reported[:, None], rows, np.where(reported[None, :], rows.T, 0.0))
    U = np.where(upper, U, 0.0)
    both = reported[:, None] & reported[None, :] & upper
    disagreements = int(np.count_nonzero(both & (rows != rows.T)))
    return U + U.T, disagreements
