"""Moment matching of batched Gaussian mixtures: one Gaussian with the mixture's mean and covariance.

For weights w_k (summing to one), means x_k and covariances P_k, the matched Gaussian has

    x = sum_k w_k x_k,    P = sum_k w_k (P_k + (x_k - x)(x_k - x)^T)

(Bar-Shalom, Li and Kirubarajan, *Estimation with Applications to Tracking and Navigation*,
2001, eq. 11.6.6-9 and -16, the IMM's mixing and combination). Two things make it work on
egotrack's states:

* **angles** — differences of angle components are wrapped to (-pi, pi] about a reference
  component (the most probable one unless given), so that headings of 3.1 and -3.1 rad average
  to pi, not to 0;
* **the heading symmetry** — heading states (psi, v, a) and (psi + pi, -v, -a) describe the
  same motion (see :func:`egotrack.analysis.metrics.canonical_heading`); a component whose
  heading differs from the reference's by more than pi/2 is first taken to the reference's
  branch (an exact reparametrisation: mean by the symmetry, covariance by its sign matrix), so
  that a C estimate and a B estimate converted into C's state average like with like.

With a single component of weight one, the result is that component (bit for bit up to the
angle wrap), so an IMM with one mode is its EKF.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..geometry import angle_mask, wrap_angle
from ..symbolic.models import is_angle_name
from . import _moment_match
from .core import full_array, symmetric

_NO_COVS = np.zeros((0, 0, 0, 0))
_NO_SIGN = np.ones(0)  # no heading symmetry: the sign is never read


def heading_symmetry(state_names: Sequence[str]) -> tuple[int, np.ndarray] | None:
    """The heading symmetry of a state: (index of the heading, sign of each component under
    (psi, v, a) -> (psi + pi, -v, -a)); None for states without a heading and a speed ``v``."""
    names = list(state_names)
    angles = [i for i, n in enumerate(names) if is_angle_name(n)]
    if "v" not in names or not angles:
        return None
    sign = np.ones(len(names))
    sign[names.index("v")] = -1.0
    if "a" in names:
        sign[names.index("a")] = -1.0
    return angles[0], sign


def align_branch(x: np.ndarray, reference: np.ndarray, symmetry: tuple[int, np.ndarray] | None,
                 P: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """*x* (..., n) (and its covariance *P*) taken by the heading symmetry to the branch of
    *reference* (broadcast against x) wherever their headings differ by more than pi/2; without
    a symmetry, unchanged. An exact reparametrisation of the same motion."""
    if symmetry is None:
        return x, P
    ipsi, sign = symmetry
    flip = np.abs(wrap_angle(x[..., ipsi] - reference[..., ipsi])) > np.pi / 2
    if not np.any(flip):
        return x, P
    flipped = x * sign
    flipped[..., ipsi] = wrap_angle(x[..., ipsi] + np.pi)
    x = np.where(flip[..., None], flipped, x)
    if P is not None:
        P = np.where(flip[..., None, None], P * np.outer(sign, sign), P)
    return x, P


def difference(x: np.ndarray, reference: np.ndarray, angle_indices: Sequence[int] = ()) -> np.ndarray:
    """x - reference with the angle components wrapped to (-pi, pi]."""
    d = np.asarray(x, dtype=float) - reference
    for i in angle_indices:
        d[..., i] = wrap_angle(d[..., i])
    return d


def components(arrays: Sequence[np.ndarray]) -> np.ndarray:
    """K >= 1 arrays of one shape (N, ...), two or more dimensions, as the components (N, K, ...)
    of N mixtures: what ``np.stack(arrays, axis=1)`` gives, in one ``concatenate`` (a third of
    np.stack's cost on the IMM's small arrays, which it stacks a dozen times a step)."""
    first = arrays[0]
    if any(a.shape != first.shape for a in arrays):
        raise ValueError(f"components: expected arrays of one shape, got {[a.shape for a in arrays]}")
    return np.concatenate(arrays, axis=1).reshape(first.shape[0], len(arrays), *first.shape[1:])


def moment_match(weights: np.ndarray, means: np.ndarray, covs: np.ndarray | None = None, *,
                 angle_indices: Sequence[int] = (), symmetry: tuple[int, np.ndarray] | None = None,
                 reference: np.ndarray | None = None, compiled: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Mean (N, n) and covariance (N, n, n) of N mixtures of K Gaussians each.

    Parameters
    ----------
    weights : ndarray, shape (N, K)
        Non-negative, each row summing to one (not checked: the filters' hot path).
    means : ndarray, shape (N, K, n)
    covs : ndarray, shape (N, K, n, n), optional
        The components' covariances; None: zero (the spread of the means only).
    angle_indices : sequence of int
        Angle components (differences wrapped to (-pi, pi], the mean wrapped).
    symmetry : (int, ndarray), optional
        :func:`heading_symmetry` of the state: components are aligned to the reference's branch.
    reference : ndarray of int, shape (N,), optional
        The component each mixture's differences are taken about (default: the largest weight).
    compiled : bool
        In one compiled call (:mod:`._moment_match`, for filters on the numba backend) instead of
        NumPy's; the same up to rounding.

    Returns
    -------
    (ndarray, ndarray)
        The matched mean and covariance.
    """
    w = np.asarray(weights, dtype=float)
    n_mix = means.shape[0]
    ref_index = np.argmax(w, axis=1) if reference is None else np.asarray(reference)
    if compiled:
        return _compiled_match(w, means, covs, angle_indices, symmetry, ref_index)
    ref = means[np.arange(n_mix), ref_index][:, None, :]  # (N, 1, n)
    means, covs = align_branch(means, ref, symmetry, covs)
    d = difference(means, ref, angle_indices)
    shift = np.einsum("nk,nki->ni", w, d)
    mean = ref[:, 0] + shift
    for i in angle_indices:
        mean[:, i] = wrap_angle(mean[:, i])
    e = d - shift[:, None, :]
    spread = np.einsum("nk,nki,nkj->nij", w, e, e)
    cov = spread if covs is None else np.einsum("nk,nkij->nij", w, covs) + spread
    return mean, symmetric(cov)


def _compiled_match(w, means, covs, angle_indices, symmetry, ref_index) -> tuple[np.ndarray, np.ndarray]:
    """:func:`moment_match` in one compiled call: the arrays at their full shapes (the compiled
    loop reads them as they are), a reference out of range refused there as NumPy's indexing
    would (IndexError)."""
    means = full_array(means, np.shape(means))
    n_mix, k, n = means.shape
    ref = np.asarray(ref_index)
    if ref.dtype.kind not in "iu":
        raise IndexError(f"reference: expected integer component indices, got {ref_index!r}")
    ipsi, sign = (-1, _NO_SIGN) if symmetry is None else (symmetry[0] % n, symmetry[1])
    # the mask as a writable copy: the type the IMM smoother's compiled pass hands over too, so that
    # both use one compiled specialization (a cold run compiles one fewer)
    return _moment_match.moment_match(
        full_array(w, (n_mix, k)), means, _NO_COVS if covs is None else full_array(covs, (n_mix, k, n, n)),
        np.array(angle_mask(n, tuple(angle_indices))), ipsi, np.asarray(sign, dtype=float),
        full_array(ref, (n_mix,), np.intp))


__all__ = ["align_branch", "components", "difference", "heading_symmetry", "moment_match"]
