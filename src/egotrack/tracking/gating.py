"""Gating: the Mahalanobis distance of every detection from every track's predicted measurement.

For track i with predicted measurement ẑ_i and innovation covariance S_i (the filter's
``predict_measurement``, the same S its update uses) and detection z_j, the innovation is
ν_ij = z_j - ẑ_i (angle components wrapped to (-π, π]) and

    d²_ij = ν_ijᵀ S_i⁻¹ ν_ij,   log g_ij = log N(ν_ij; 0, S_i) = -(d²_ij + log det(2π S_i)) / 2.

A pair is kept when d²_ij <= γ, the χ²(m) quantile of the gate probability P_G. The distances
are computed batched over tracks × detections, in blocks of at most ``BLOCK_PAIRS`` pairs so that
the memory stays bounded whatever the clutter; what follows (association) sees only the kept
pairs, so its cost is bounded by the gate, not by the number of detections.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from ..analysis.metrics import chi2_quantile
from ..geometry import angle_mask, wrap_angle
from .compiled import gate_pairs

#: Pairs (tracks × detections) evaluated per block.
BLOCK_PAIRS = 1 << 18


def gate_threshold(probability: float, dim: int) -> float:
    """γ: the χ² quantile with *dim* degrees of freedom at the gate probability."""
    return chi2_quantile(probability, dim)


class Gating(NamedTuple):
    """The pairs inside the gate, sorted by track then detection: ``track`` (G,), ``detection``
    (G,), ``d2`` (G,) and ``log_g`` (G,) = log N(ν; 0, S); ``n_tracks`` and ``n_detections``
    of the scan."""

    track: np.ndarray
    detection: np.ndarray
    d2: np.ndarray
    log_g: np.ndarray
    n_tracks: int
    n_detections: int

    @property
    def gated_detections(self) -> np.ndarray:
        """(D,) bool: the detection lies in at least one track's gate."""
        out = np.zeros(self.n_detections, dtype=bool)
        out[self.detection] = True
        return out


def gate(z_pred: np.ndarray, S: np.ndarray, detections: np.ndarray, threshold: float,
         angle_components: Sequence[int] = (), *, compiled: bool = False) -> Gating:
    """Pairs of tracks and detections inside the χ² gate (module docstring).

    Parameters
    ----------
    z_pred : numpy.ndarray, shape (T, m)
        Predicted measurements.
    S : numpy.ndarray, shape (T, m, m)
        Innovation covariances (symmetric positive definite).
    detections : numpy.ndarray, shape (D, m)
        The scan's detections (finite; checked by the caller).
    threshold : float
        γ: pairs with d² <= γ are kept.
    angle_components : sequence of int
        Measurement components that are angles (wrapped in the innovation).
    compiled : bool
        Use the compiled gate (:func:`.compiled.gate_pairs`: d² from a Cholesky factor of S, the
        same pairs up to rounding), unless some S has no Cholesky factor.

    Returns
    -------
    Gating
    """
    T, m = z_pred.shape
    D = detections.shape[0]
    if compiled:
        track, det, d2, log_g, ok = gate_pairs(np.ascontiguousarray(z_pred), np.ascontiguousarray(S),
                                               np.ascontiguousarray(detections), float(threshold),
                                               angle_mask(m, tuple(angle_components)))
        if ok:
            return Gating(track, det, d2, log_g, T, D)
    S_inv = np.linalg.inv(S)
    log_norm = -0.5 * (np.linalg.slogdet(S)[1] + m * np.log(2 * np.pi))
    block = max(1, BLOCK_PAIRS // max(T, 1))
    parts = [_block(z_pred, S_inv, detections[start:start + block], start, threshold, angle_components)
             for start in range(0, D, block)]
    if len(parts) == 1:  # np.nonzero's order: by track, then detection
        track, det, d2 = parts[0]
    elif parts:
        track, det, d2 = (np.concatenate(p) for p in zip(*parts, strict=True))
        order = np.lexsort((det, track))
        track, det, d2 = track[order], det[order], d2[order]
    else:
        track = det = np.zeros(0, dtype=np.intp)
        d2 = np.zeros(0)
    return Gating(track, det, d2, log_norm[track] - 0.5 * d2, T, D)


def _block(z_pred, S_inv, z, start: int, threshold: float, angle_components):
    """The gated pairs of the detections *z* (B, m), the block at *start* of the scan's."""
    nu = z[None, :, :] - z_pred[:, None, :]  # (T, B, m)
    for i in angle_components:
        nu[..., i] = wrap_angle(nu[..., i])
    d2 = np.sum(np.matmul(nu, S_inv) * nu, axis=2)  # S⁻¹ symmetric; batched matmul beats a 3-operand einsum
    t, b = np.nonzero(d2 <= threshold)
    return t, b + start if start else b, d2[t, b]

__all__ = ["BLOCK_PAIRS", "Gating", "gate", "gate_threshold"]
