"""Independent numeric truth for the tests: global ODEs and coordinate maps in plain NumPy.

Nothing here uses egotrack's symbolic code: the global vector fields, the coordinate maps and
their inverses are written out by hand from the paper (app_rotations, app_CTRA_model), and
trajectories come from SciPy's DOP853 integrator at tight tolerances.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

RTOL = ATOL = 1e-13


def rot(psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, s], [-s, c]])


def drot(psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[-s, c], [-c, -s]])


# -- global vector fields (noise constant) ------------------------------------------------

def f_ctra(x, nu):
    _, _, psi, w, v, a = x
    return np.array([v * np.cos(psi), v * np.sin(psi), w, nu[0], a, nu[1]])


def f_ctrv(x, nu):
    _, _, psi, w, v = x
    return np.array([v * np.cos(psi), v * np.sin(psi), w, nu[0], nu[1]])


def f_chain(x, nu):
    return np.concatenate([x[2:], nu])


TARGET_FIELDS = {"wnj": f_chain, "wna": f_chain, "ctra": f_ctra, "ctrv": f_ctrv}


def ego_cartesian(e):
    """CTRA ego -> position, velocity, acceleration over ground."""
    _, _, psi, w, v, a = e
    c, s = np.cos(psi), np.sin(psi)
    return [np.array(e[:2]), v * np.array([c, s]), np.array([a * c - v * w * s, a * s + v * w * c])]


# -- coordinate maps ----------------------------------------------------------------------

def m_pure(xt, e, axes=None):
    order = len(xt) // 2
    th, w = axes if axes is not None else (e[2], e[3])
    r, dr = rot(th), drot(th)
    d = [xt[2 * j:2 * j + 2] - ego_cartesian(e)[j] for j in range(order)]
    out = [r @ d[0]]
    if order >= 2:
        out.append(w * dr @ d[0] + r @ d[1])
    if order >= 3:
        out.append(-w**2 * r @ d[0] + 2 * w * dr @ d[1] + r @ d[2])
    return np.concatenate(out)


def m_pure_inv(xr, e):
    order = len(xr) // 2
    r, dr, w = rot(e[2]), drot(e[2]), e[3]
    big = np.zeros((2 * order, 2 * order))
    blocks = {(0, 0): r, (1, 0): w * dr, (1, 1): r, (2, 0): -w**2 * r, (2, 1): 2 * w * dr, (2, 2): r}
    for (i, j), b in blocks.items():
        if i < order:
            big[2 * i:2 * i + 2, 2 * j:2 * j + 2] = b
    delta = np.linalg.solve(big, xr)
    return delta + np.concatenate(ego_cartesian(e)[:order])


def m_mixed(xt, e, axes=None):
    r = rot(axes[0] if axes is not None else e[2])
    return np.concatenate([r @ (xt[:2] - e[:2])] + [r @ xt[2 * j:2 * j + 2] for j in range(1, len(xt) // 2)])


def m_mixed_inv(xr, e):
    rt = rot(e[2]).T
    return np.concatenate([rt @ xr[:2] + e[:2]] + [rt @ xr[2 * j:2 * j + 2] for j in range(1, len(xr) // 2)])


def m_mixed_ctra(xt, e, axes=None):
    r = rot(axes[0] if axes is not None else e[2])
    return np.concatenate([r @ (xt[:2] - e[:2]), [xt[2] - e[2]], xt[3:]])


def m_mixed_ctra_inv(xr, e):
    return np.concatenate([rot(e[2]).T @ xr[:2] + e[:2], [xr[2] + e[2]], xr[3:]])


# ``axes=(theta, omega)`` expresses the coordinates in axes at heading theta turning at omega
# instead of the ego's own (the paper's closed forms use theta = psi0 + psi_dot0 t, omega = psi_dot0).

MAPS = {"pure_relative": (m_pure, m_pure_inv), "mixed": (m_mixed, m_mixed_inv),
        "mixed_ctra": (m_mixed_ctra, m_mixed_ctra_inv)}


def integrate(target: str, xt0, e0, nu_t, nu_e, t_end: float, dense: bool = False):
    """Integrate target and ego jointly with the noise held constant; returns states at t_end
    (or the dense solution)."""
    ft = TARGET_FIELDS[target]
    n = len(xt0)

    def rhs(_, z):
        return np.concatenate([ft(z[:n], nu_t), f_ctra(z[n:], nu_e)])

    sol = solve_ivp(rhs, (0.0, t_end), np.concatenate([xt0, e0]), method="DOP853", rtol=RTOL, atol=ATOL,
                    dense_output=dense)
    if dense:
        return sol.sol
    z = sol.y[:, -1]
    return z[:n], z[n:]


def relative_transition(target: str, coordinates: str, xr0, e0, nu_t, nu_e, dt: float):
    """The conjugation oracle: m(F_t(m^-1(xr0; e0)), F_ego(e0)) by fine-step integration."""
    m, m_inv = MAPS[coordinates]
    xt0 = m_inv(np.asarray(xr0, float), np.asarray(e0, float))
    xt1, e1 = integrate(target, xt0, np.asarray(e0, float), nu_t, nu_e, dt)
    out = m(xt1, e1)
    if coordinates == "mixed_ctra":
        out[2] = xr0[2] + np.angle(np.exp(1j * (out[2] - xr0[2])))  # no 2 pi ambiguity
    return out
