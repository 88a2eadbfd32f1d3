"""Where the exact and paper variants differ: F, A, B, G at typical states (docs/transitions.md).

2000 random states: range 5-60 m, ego speed 10-30 m/s, |yaw rate| <= 0.3 rad/s, dt = 40 ms.
"""

import numpy as np

import egotrack as et

rng = np.random.default_rng(0)
N = 2000


def typical_states(name: str) -> tuple[np.ndarray, np.ndarray]:
    u = rng.uniform
    ego = np.column_stack([np.zeros(N), np.zeros(N), u(-np.pi, np.pi, N), u(-0.3, 0.3, N), u(10, 30, N), u(-2, 2, N)])
    if name == "C":
        rel = np.column_stack([u(5, 60, N), u(-10, 10, N), u(-0.3, 0.3, N), u(-0.3, 0.3, N), u(10, 30, N),
                               u(-2, 2, N)])
    else:
        rel = np.column_stack([u(5, 60, N), u(-10, 10, N), u(-5, 5, N), u(-2, 2, N), u(-2, 2, N), u(-2, 2, N)])
        if name == "B":  # mixed velocities are over ground: a followed car moves like the ego
            rel[:, 2] += ego[:, 4]
    return rel, ego


for name in "ABC":
    exact, paper = et.relative_model(name), et.relative_model(name, variant="paper")
    rel, ego = typical_states(name)
    got_e = exact.linearize(rel, ego, 0.04)
    got_p = paper.linearize(rel, ego, 0.04)
    d_f, d_a, d_b, d_g = (np.abs(a - b) for a, b in zip(got_e, got_p, strict=True))
    print(f"{name}: max|dF| = {d_f.max():.1e}, max|dA| = {d_a.max():.1e}, max|dB| = {d_b.max():.1e}")
    print("   max|dG| per noise column:", np.array2string(d_g.max(axis=(0, 1)), precision=3))
    print("   median|dG| of the ego psi_ddot column, per row:",
          np.array2string(np.median(d_g[:, :, 2], axis=0), precision=3))
