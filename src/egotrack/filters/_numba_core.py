"""The EKF equations of ``core.py`` as Numba kernels, one track per loop iteration.

Optional (the ``numba`` backend): imported only when a filter's model uses it. The kernels do
exactly what ``core.predict`` and ``core.update`` do — P' = A P A^T + Q; Joseph-form update with
angle wrapping, masks, NIS and log-likelihood — and the tests compare them with those.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, error_model="numpy")
def _wrap(a):
    return math.pi - np.mod(math.pi - a, 2.0 * math.pi)


@numba.njit(cache=True, error_model="numpy")
def _symmetrize_into(M, out, t):
    n = M.shape[0]
    for i in range(n):
        for j in range(n):
            out[t, i, j] = 0.5 * (M[i, j] + M[j, i])


@numba.njit(cache=True, error_model="numpy")
def _mm(X, Y, out):
    """out = X Y"""
    for i in range(X.shape[0]):
        for j in range(Y.shape[1]):
            s = 0.0
            for k in range(X.shape[1]):
                s += X[i, k] * Y[k, j]
            out[i, j] = s


@numba.njit(cache=True, error_model="numpy")
def _mmt(X, Y, out):
    """out = X Y^T"""
    for i in range(X.shape[0]):
        for j in range(Y.shape[0]):
            s = 0.0
            for k in range(X.shape[1]):
                s += X[i, k] * Y[j, k]
            out[i, j] = s


@numba.njit(cache=True, error_model="numpy")
def predict_kernel(mean, A, P, Q, angles, x_out, P_out):
    N, n = mean.shape
    tmp = np.empty((n, n))
    M = np.empty((n, n))
    for t in range(N):
        for i in range(n):
            x_out[t, i] = mean[t, i]
        for i in angles:
            x_out[t, i] = _wrap(x_out[t, i])
        _mm(A[t], P[t], tmp)
        _mmt(tmp, A[t], M)
        M += Q[t]
        _symmetrize_into(M, P_out, t)


@numba.njit(cache=True, error_model="numpy")
def update_kernel(x, P, z, z_pred, H, R, mask, angle_z, angle_x, x_out, P_out, innov_out, S_out, nis_out, ll_out):
    N, n = x.shape
    m = z.shape[1]
    HP = np.empty((m, n))
    K = np.empty((n, m))
    L = np.empty((m, m))
    IKH = np.empty((n, n))
    T = np.empty((n, n))
    M = np.empty((n, n))
    KR = np.empty((n, m))
    innov = np.empty(m)
    y = np.empty(m)
    for t in range(N):
        if not mask[t]:
            for i in range(n):
                x_out[t, i] = x[t, i]
                for j in range(n):
                    P_out[t, i, j] = P[t, i, j]
            for i in range(m):
                innov_out[t, i] = np.nan
            nis_out[t] = np.nan
            ll_out[t] = np.nan
            continue
        for i in range(m):
            innov[i] = z[t, i] - z_pred[t, i]
        for i in angle_z:
            innov[i] = _wrap(innov[i])
        _mm(H[t], P[t], HP)
        _mmt(HP, H[t], S_out[t])
        S_out[t] += R[t]
        for i in range(m):
            for j in range(i + 1, m):
                v = 0.5 * (S_out[t, i, j] + S_out[t, j, i])
                S_out[t, i, j] = v
                S_out[t, j, i] = v
        # Cholesky S = L L^T
        logdet = 0.0
        for i in range(m):
            for j in range(i + 1):
                s = S_out[t, i, j]
                for k in range(j):
                    s -= L[i, k] * L[j, k]
                if i == j:
                    L[i, i] = math.sqrt(s)
                    logdet += 2.0 * math.log(L[i, i])
                else:
                    L[i, j] = s / L[j, j]
        # K^T = S^-1 H P (column by column), y = S^-1 innovation
        for c in range(n + 1):
            for i in range(m):
                s = HP[i, c] if c < n else innov[i]
                for k in range(i):
                    s -= L[i, k] * y[k]
                y[i] = s / L[i, i]
            for i in range(m - 1, -1, -1):
                s = y[i]
                for k in range(i + 1, m):
                    s -= L[k, i] * y[k]
                y[i] = s / L[i, i]
            if c < n:
                for i in range(m):
                    K[c, i] = y[i]
            else:
                nis = 0.0
                for i in range(m):
                    nis += innov[i] * y[i]
                for i in range(n):
                    s = 0.0
                    for k in range(m):
                        s += K[i, k] * innov[k]
                    x_out[t, i] = x[t, i] + s
        for i in angle_x:
            x_out[t, i] = _wrap(x_out[t, i])
        _mm(K, H[t], IKH)  # I - K H
        for i in range(n):
            for j in range(n):
                IKH[i, j] = (1.0 if i == j else 0.0) - IKH[i, j]
        _mm(IKH, P[t], T)
        _mmt(T, IKH, M)  # Joseph form: (I - KH) P (I - KH)^T + K R K^T
        _mm(K, R[t], KR)
        _mmt(KR, K, T)
        M += T
        _symmetrize_into(M, P_out, t)
        for i in range(m):
            innov_out[t, i] = innov[i]
        nis_out[t] = nis
        ll_out[t] = -0.5 * (nis + logdet + m * math.log(2.0 * math.pi))
