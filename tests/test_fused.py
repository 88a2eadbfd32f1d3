"""The fused compiled filter kernels (filters/kernels.py) against the readable reference equations
(filters/core.py with the processes' ``terms``): the same means, covariances, S, NIS and
log-likelihoods to 1e-10, for every model and sensor, both backends, masks, per-track Δt, angles
across ±π and N = 0, 1, 7, 1000; and the guards: bad input is refused by name and changes
nothing, a track that cannot be updated is left at its prior with the reason."""

import copy
import zlib

import numpy as np
import pytest
import sympy as sp

import egotrack as et
from egotrack import sensors
from egotrack.defaults import PAPER_CTRA_NOISE
from egotrack.filters import (
    EgoEstimator,
    FilterWarning,
    Gaussian,
    core,
    global_ekf,
    reference_step,
    relative_ekf,
    run_filter,
)
from egotrack.filters.global_baseline import joint_sensor, pair_model
from egotrack.filters.imm import InteractingMultipleModel
from egotrack.filters.perturbation import heading_perturbation
from egotrack.geometry import wrap_angle

BACKENDS = ("numba", "numpy")
P_EGO = np.diag([0.0, 0.0, 1e-4, 1e-4, 1e-2, 4e-2])
V_CTRA = np.diag([*PAPER_CTRA_NOISE, *PAPER_CTRA_NOISE])


def _unicycle() -> et.GlobalModel:
    """A user's own target model: a unicycle whose speed relaxes to 25 m/s (from expressions)."""
    x, y, psi, v = sp.symbols("x y psi v", real=True)
    w_psi, w_v = sp.symbols("w_psi w_v", real=True)
    v_dot = (25 - v) / 5
    return et.GlobalModel.from_expressions(
        "unicycle", [x, y, psi, v], [w_psi, w_v], [v * sp.cos(psi), v * sp.sin(psi), w_psi, v_dot + w_v],
        layout=et.Layout("heading"),
        kinematics=[x, y, psi, 0, v * sp.cos(psi), v * sp.sin(psi), v_dot * sp.cos(psi), v_dot * sp.sin(psi)])


def _model(name: str, backend: str):
    if name == "user":  # constant-velocity target in ego-fixed coordinates, a combination of the user's
        return et.relative_model(target="wna", coordinates="pure_relative", backend=backend)
    if name == "unicycle":  # derived from the user's expressions (the Lie series of a non-polynomial field)
        return et.RelativeModel(et.derive(target=_unicycle(), coordinates="mixed_ctra"), backend=backend)
    if name == "ctrv":
        return et.relative_model(target="ctrv", coordinates="mixed_ctra", backend=backend)
    return et.relative_model(name.removesuffix("+extra"), backend=backend)


def _filter(name: str, backend: str):
    m = _model(name, backend)
    q = m.n_noise - 2
    V = np.diag([*([30.0] * q if m.dynamics.target.layout.kind == "cartesian" else [1.0, 25.0][:q]),
                 *PAPER_CTRA_NOISE])
    extra = heading_perturbation(m, 1e-3) if name.endswith("+extra") else None  # a user's further noise
    return m, relative_ekf(m, V, second_order=(name == "A"), extra_noise=extra)


def _states(m, n: int, rng):
    """Plausible relative states, a third of them with psi_rel close to ±pi (wrapping), targets
    ahead, beside and behind (radar azimuths across ±pi)."""
    names = m.state_names
    x = np.zeros((n, m.n))
    x[:, 0] = rng.uniform(-40, 60, n)
    x[:, 1] = rng.uniform(-15, 15, n)
    behind = np.arange(n) % 3 == 2
    x[behind, 0] = rng.uniform(-40, -10, behind.sum())
    x[behind, 1] = rng.choice([-1e-3, 1e-3], behind.sum())  # azimuth ~ ±pi
    for i, s in enumerate(names[2:], start=2):
        if s == "psi_rel":
            x[:, i] = np.where(np.arange(n) % 3 == 1, np.pi - rng.uniform(0, 1e-3, n), rng.uniform(-1, 1, n))
        elif s == "v":
            x[:, i] = rng.uniform(2, 25, n)
        else:
            x[:, i] = rng.normal(0, 1, n)
    A = rng.normal(size=(n, m.n, m.n))
    P = 0.05 * A @ np.swapaxes(A, 1, 2) + np.eye(m.n) * 0.01
    return Gaussian(x, P)


def _ego(n: int, rng):
    return np.column_stack([rng.normal(0, 50, n), rng.normal(0, 50, n), rng.uniform(-np.pi, np.pi, n),
                            rng.normal(0, 0.1, n), rng.uniform(5, 25, n), rng.normal(0, 1, n)])


def _close(a, b, what):
    a, b = np.asarray(a), np.asarray(b)
    finite = np.abs(b[np.isfinite(b)])
    scale = max(1.0, float(finite.max())) if finite.size else 1.0
    np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * scale, err_msg=what)
    assert np.array_equal(np.isnan(a), np.isnan(b)), what


def _same_update(fused, ref):
    _close(fused.state.x, ref.state.x, "x")
    _close(fused.state.P, ref.state.P, "P")
    _close(fused.S, ref.S, "S")
    _close(fused.nis, ref.nis, "nis")
    _close(fused.log_likelihood, ref.log_likelihood, "log_likelihood")
    _close(fused.innovation, ref.innovation, "innovation")
    assert np.array_equal(fused.mask, ref.mask)


CASES = [(name, sensor) for name in ("A", "B", "C", "C+extra", "user", "ctrv", "unicycle")
         for sensor in ("position", "radar")]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name, sensor_kind", CASES)
def test_fused_step_equals_the_reference_equations(name, sensor_kind, backend):
    rng = np.random.default_rng(zlib.crc32(f"{name}/{sensor_kind}".encode()))
    m, ekf = _filter(name, backend)
    sensor = sensors.relative_position(m, [0.4, 0.6]) if sensor_kind == "position" else sensors.radar(m, 0.5, 0.01,
                                                                                                       0.3)
    for n in (0, 1, 7, 1000):
        state = _states(m, n, rng)
        x_ego, x_ego_z = _ego(n, rng), _ego(n, rng)
        dt = rng.uniform(0.01, 0.2, n)
        mask = rng.uniform(size=n) > 0.3
        truth = m.transition(state.x, x_ego, dt) if n else state.x
        z = sensor.h(truth, x_ego_z) + rng.normal(size=(n, sensor.dim)) * 0.05 if n else np.zeros((0, sensor.dim))
        z[~mask] = np.nan  # allowed where masked
        fused = ekf.step(state, dt, z, sensor, x_ego, P_EGO, x_ego_z=x_ego_z, P_ego_z=P_EGO, mask=mask)
        ref = reference_step(ekf, state, dt, z, sensor, x_ego, P_EGO, x_ego_z, P_EGO, mask)
        _same_update(fused, ref)
        assert fused.state.checked and not np.any(fused.status)
        if sensor.n_aux:  # the ego at the measurement without its covariance: the kernel without that input
            _same_update(ekf.step(state, dt, z, sensor, x_ego, P_EGO, x_ego_z=x_ego_z, mask=mask),
                         reference_step(ekf, state, dt, z, sensor, x_ego, P_EGO, x_ego_z, None, mask))
        # predict, then update: the same as the fused step
        prior = ekf.predict(state, dt, x_ego, P_EGO)
        F, A, Q = ekf.process.terms(state.x, dt, x_ego, P_EGO)
        ref_prior = core.predict(F, A, state.P, Q, ekf.angle_indices)
        _close(prior.x, ref_prior.x, "predicted x")
        _close(prior.P, ref_prior.P, "predicted P")
        apart = ekf.update(prior, z, sensor, x_ego_z, P_EGO, mask=mask)
        _same_update(apart, ref)
        ref_u = reference_step(ekf, prior, None, z, sensor, x_ego_z, P_EGO, mask=mask, update_only=True)
        _same_update(apart, ref_u)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", ["A", "C", "unicycle"])
def test_a_radar_azimuth_across_pi_is_wrapped_in_the_innovation(name, backend):
    """Targets behind the ego measured just across ±π from their predicted azimuth: the raw
    difference is near 2π, the innovation the small angle. The test above never had a raw
    difference beyond π (its targets drift off ±π before they are measured; an audit removed the
    kernels' azimuth wrap and it still passed), so this one builds z from the prediction itself."""
    rng = np.random.default_rng(zlib.crc32(f"azimuth/{name}".encode()))
    m, ekf = _filter(name, backend)
    sensor = sensors.radar(m, 0.5, 0.01, 0.3)
    (az,) = sensor.angle_components
    n = 60
    state = _states(m, n, rng)
    x_ego, x_ego_z = _ego(n, rng), _ego(n, rng)
    dt = rng.uniform(0.01, 0.2, n)
    prior = ekf.predict(state, dt, x_ego, P_EGO)
    predicted = sensor.h(prior.x, x_ego_z)
    z = predicted + rng.normal(size=(n, sensor.dim)) * 0.05
    near = np.abs(predicted[:, az]) > 2.5
    past = (np.pi - np.abs(predicted[near, az]) + rng.uniform(0.005, 0.05, near.sum())) * np.sign(predicted[near, az])
    z[near, az] = wrap_angle(predicted[near, az] + past)  # just across ±π
    assert np.sum(np.abs(z[:, az] - predicted[:, az]) > np.pi) >= 10  # the case this test is for
    fused = ekf.step(state, dt, z, sensor, x_ego, P_EGO, x_ego_z=x_ego_z, P_ego_z=P_EGO)
    ref = reference_step(ekf, state, dt, z, sensor, x_ego, P_EGO, x_ego_z, P_EGO)
    _same_update(fused, ref)
    assert np.all(np.abs(fused.innovation[near, az]) < 1.0)  # the angle across ±π, not 2π less it
    apart = ekf.update(prior, z, sensor, x_ego_z, P_EGO)
    _same_update(apart, reference_step(ekf, prior, None, z, sensor, x_ego_z, P_EGO, update_only=True))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("sensor_kind", ["position", "radar"])
def test_one_ego_for_every_target_is_read_in_place_with_the_same_numbers(sensor_kind, backend):
    """The tracker's case: one ego estimate (a broadcast view, and one P_ego) for all N targets.
    The kernels read its single row for every track instead of a copy per track; the step,
    predict and update equal the reference given the ego repeated N times, and the views given
    are left as they were."""
    rng = np.random.default_rng(11)
    m, ekf = _filter("C", backend)
    sensor = sensors.relative_position(m, [0.4, 0.6]) if sensor_kind == "position" else sensors.radar(m, 0.5, 0.01,
                                                                                                       0.3)
    n = 9
    state = _states(m, n, rng)
    ego, ego_z = _ego(1, rng)[0], _ego(1, rng)[0]
    shared, shared_z = np.broadcast_to(ego, (n, 6)), np.broadcast_to(ego_z, (n, 6))
    tiled, tiled_z = np.tile(ego, (n, 1)), np.tile(ego_z, (n, 1))
    dt = rng.uniform(0.01, 0.2, n)
    mask = rng.uniform(size=n) > 0.3
    z = sensor.h(m.transition(state.x, tiled, dt), tiled_z) + rng.normal(size=(n, sensor.dim)) * 0.05
    z[~mask] = np.nan
    fused = ekf.step(state, dt, z, sensor, shared, P_EGO, x_ego_z=shared_z, P_ego_z=P_EGO, mask=mask)
    _same_update(fused, reference_step(ekf, state, dt, z, sensor, tiled, P_EGO, tiled_z, P_EGO, mask))
    one = Gaussian(shared, np.broadcast_to(P_EGO, (n, 6, 6)))  # the ego estimator's Gaussian, broadcast
    prior = ekf.predict(state, dt, one)
    F, A, Q = ekf.process.terms(state.x, dt, tiled, P_EGO)
    ref_prior = core.predict(F, A, state.P, Q, ekf.angle_indices)
    _close(prior.x, ref_prior.x, "predicted x")
    _close(prior.P, ref_prior.P, "predicted P")
    apart = ekf.update(prior, z, sensor, shared_z, P_EGO, mask=mask)
    _same_update(apart, reference_step(ekf, prior, None, z, sensor, tiled_z, P_EGO, mask=mask, update_only=True))
    assert np.array_equal(shared, tiled) and np.array_equal(shared_z, tiled_z)


@pytest.mark.parametrize("backend", BACKENDS)
def test_global_baseline_and_ego_estimator_kernels_equal_the_reference(backend):
    rng = np.random.default_rng(5)
    est = EgoEstimator()
    ego_ekf = global_ekf("ctra", np.diag(PAPER_CTRA_NOISE), backend=backend)
    joint = global_ekf(pair_model(), np.diag([*PAPER_CTRA_NOISE, *PAPER_CTRA_NOISE]), backend=backend)
    cases = [(ego_ekf, est.sensor, 6), (joint, joint_sensor([0.5, 0.7], est.sensor), 12)]
    for ekf, sensor, nx in cases:
        assert ekf.backend == backend
        for n in (0, 1, 7, 1000):
            x = np.column_stack([rng.normal(0, 30, (n, 2)), np.pi - rng.uniform(0, 0.01, n), rng.normal(0, 0.1, n),
                                 rng.uniform(5, 25, n), rng.normal(0, 1, n)])
            if nx == 12:
                x = np.concatenate([x, _ego(n, rng)], axis=1)
            A = rng.normal(size=(n, nx, nx))
            state = Gaussian(x, 0.02 * A @ np.swapaxes(A, 1, 2) + 0.01 * np.eye(nx))
            dt = rng.uniform(0.01, 0.1, n)
            mask = rng.uniform(size=n) > 0.2
            z = sensor.h(x) + rng.normal(size=(n, sensor.dim)) * 0.1
            _same_update(ekf.step(state, dt, z, sensor, mask=mask), reference_step(ekf, state, dt, z, sensor,
                                                                                    mask=mask))
            prior = ekf.predict(state, dt)  # predict-only and update-only kernels too (an audit's gap)
            F, A, Q = ekf.process.terms(state.x, dt)
            ref_prior = core.predict(F, A, state.P, Q, ekf.angle_indices)
            _close(prior.x, ref_prior.x, "predicted x")
            _close(prior.P, ref_prior.P, "predicted P")
            _same_update(ekf.update(prior, z, sensor, mask=mask),
                         reference_step(ekf, prior, None, z, sensor, mask=mask, update_only=True))


@pytest.mark.parametrize("backend", BACKENDS)
def test_sensors_of_one_h_that_wrap_different_angles_get_their_own_kernels(backend):
    """Two sensors of the same measurement function, one wrapping its component as an angle and
    one not, used on one filter: each runs its own kernel, as the reference does. The filter had
    keyed its kernels by the function alone, so the second sensor ran the first one's (found by
    review: an unwrapped heading innovation of -6.2 came out as 0.083)."""
    from egotrack.symbolic.models import CTRA

    xs, _ = CTRA.symbols()
    R = np.array([[1e-2]])
    wrapped, plain = (sensors.compile_sensor("heading", ("psi",), [xs[2]], list(xs), [], R, angle_components=angles,
                                             state_space=CTRA.key()) for angles in ((0,), ()))
    assert wrapped.key == plain.key
    ekf = global_ekf("ctra", np.diag(PAPER_CTRA_NOISE), backend=backend)
    state = Gaussian(np.array([[0.0, 0.0, 3.1, 0.0, 10.0, 0.0]]), 0.1 * np.eye(6)[None])
    z = np.array([[-3.1]])
    for sensor in (wrapped, plain, wrapped):
        got = ekf.update(state, z, sensor)
        _same_update(got, reference_step(ekf, state, None, z, sensor, update_only=True))
    np.testing.assert_allclose(ekf.update(state, z, plain).innovation, [[-6.2]], rtol=1e-12)
    np.testing.assert_allclose(ekf.update(state, z, wrapped).innovation, [[2 * np.pi - 6.2]], rtol=1e-12)


def test_the_two_backends_agree_on_a_long_radar_run_with_dropouts():
    """numba and numpy backends over 60 steps of radar with 30 % dropouts: the whole history to 1e-10."""
    from egotrack.filters import initialize_paper, run_filter

    rng = np.random.default_rng(8)
    k, n = 60, 7
    ego = np.tile([0.0, 0.0, 0.3, 0.05, 15.0, 0.2], (k, n, 1))
    ref_model = et.relative_model("C", backend="numpy")
    truth = [np.column_stack([rng.uniform(10, 40, n), rng.uniform(-5, 5, n), rng.uniform(-3, 3, n), np.zeros(n),
                              rng.uniform(5, 20, n), np.zeros(n)])]
    for _ in range(k - 1):
        truth.append(ref_model.transition(truth[-1], ego[0], 0.04))
    radar0 = sensors.radar(ref_model, 0.5, 0.01, 0.3)
    z = np.stack([radar0.h(t, ego[0]) for t in truth]) + rng.normal(size=(k, n, 3)) * [0.5, 0.01, 0.3]
    mask = rng.uniform(size=(k, n)) > 0.3
    p_ego = np.tile(P_EGO, (k, n, 1, 1))
    runs = []
    for backend in BACKENDS:
        m = et.relative_model("C", backend=backend)
        radar = sensors.radar(m, 0.5, 0.01, 0.3)
        ekf = relative_ekf(m, V_CTRA)
        init = initialize_paper(m, truth[0][:, :2], np.eye(2) * 0.25)
        runs.append(run_filter(ekf, init, np.full(k, 0.04), z, radar, x_ego=ego, P_ego=p_ego, mask=mask))
    a, b = runs
    for f in ("x", "P", "nis", "log_likelihood", "innovation"):
        _close(getattr(a, f), getattr(b, f), f)


class TestGuards:
    def _setup(self, backend="numba"):
        m = et.relative_model("C", backend=backend)
        ekf = relative_ekf(m, V_CTRA)
        rng = np.random.default_rng(1)
        state = _states(m, 5, rng)
        return m, ekf, state, _ego(5, rng)

    @pytest.mark.parametrize("backend", BACKENDS)
    def test_non_finite_inputs_are_named_with_the_first_bad_track_and_nothing_changes(self, backend):
        m, ekf, state, xe = self._setup(backend)
        sensor = sensors.radar(m)
        z = sensor.h(state.x, xe)
        x_before, P_before = state.x.copy(), state.P.copy()
        bad_z = z.copy()
        bad_z[3, 1] = np.inf
        bad_z[4, 0] = np.nan  # (two bad tracks: the first is named; an audit's point)
        with pytest.raises(et.InputError, match="z: non-finite measurement for track 3"):
            ekf.step(state, 0.04, bad_z, sensor, xe, P_EGO)
        bad_xe = xe.copy()
        bad_xe[2, 4] = np.nan
        bad_xe[4, 0] = np.inf
        with pytest.raises(et.InputError, match="x_ego: non-finite entry nan for track 2"):
            ekf.step(state, 0.04, z, sensor, bad_xe, P_EGO)
        bad_pe = np.tile(P_EGO, (5, 1, 1))
        bad_pe[4, 3, 3] = np.nan
        bad_pe[1, 2, 2] = np.inf
        for call in (lambda: ekf.predict(state, 0.04, xe, bad_pe), lambda: ekf.step(state, 0.04, z, sensor, xe, bad_pe),
                     lambda: ekf.step(state, 0.04, z, sensor, xe, P_EGO, x_ego_z=xe, P_ego_z=bad_pe)):
            with pytest.raises(et.InputError, match="P_ego(_z)?: covariance of track 1 has non-finite entries"):
                call()
        with pytest.raises(et.InputError, match="dt: time steps must be finite.*track 1"):
            ekf.step(state, np.array([0.04, -1, 0.04, 0.04, 0.04]), z, sensor, xe, P_EGO)
        with pytest.raises(et.InputError, match="<= 1000"):
            ekf.predict(state, 1e5, xe, P_EGO)
        np.testing.assert_array_equal(state.x, x_before)
        np.testing.assert_array_equal(state.P, P_before)

    @pytest.mark.parametrize("backend", BACKENDS)
    def test_a_validated_broadcast_ego_stays_one_private_row(self, backend):
        """``validated()`` of one ego broadcast to every target keeps a broadcast, of a copy of its
        row: the kernels read that row in place (before, a copy of all N rows at every call made
        the bench's model C 23-46 % slower, found by review), the caller may change its row
        afterwards, and the step's numbers are those of the same ego given as full arrays. A
        transposed input is copied C-contiguous (what the kernels read without another copy)."""
        m, ekf, state, xe = self._setup(backend)
        sensor = sensors.relative_position(m, 0.5)
        row, cov = xe[:1].copy(), P_EGO.copy()
        ego = Gaussian(np.broadcast_to(row, (5, 6)), np.broadcast_to(cov, (5, 6, 6))).validated()
        assert ego.checked and ego.x.strides[0] == 0 and ego.P.strides[0] == 0
        assert not ego.x.flags.writeable and not ego.P.flags.writeable
        assert not np.shares_memory(ego.x, row) and not np.shares_memory(ego.P, cov)
        full_x, full_P = np.repeat(row, 5, axis=0), np.tile(cov, (5, 1, 1))
        z = sensor.h(state.x, full_x)
        want = ekf.step(state, 0.04, z, sensor, full_x, full_P)
        row[0, 4] += 1.0  # the caller's arrays change: the validated ego does not
        cov[2, 2] = -1.0
        got = ekf.step(state, 0.04, z, sensor, ego)
        for f in ("innovation", "S", "nis", "log_likelihood"):
            np.testing.assert_array_equal(getattr(got, f), getattr(want, f))
        np.testing.assert_array_equal(got.state.x, want.state.x)
        np.testing.assert_array_equal(got.state.P, want.state.P)
        transposed = Gaussian(np.asfortranarray(state.x), np.asfortranarray(state.P)).validated()
        assert transposed.x.flags.c_contiguous and transposed.P.flags.c_contiguous
        np.testing.assert_array_equal(transposed.P, state.P)

    @pytest.mark.parametrize("backend", BACKENDS)
    def test_strided_steps_and_a_validated_broadcast_state_run_as_contiguous_ones(self, backend):
        """A strided or broadcast dt, and a state that ``validated`` kept as a broadcast of one
        track, give the numbers of the same values in contiguous arrays: the numba backend raised a
        bare ValueError (C-contiguous arrays expected) for both (found by review). A boolean dt is
        refused, not taken as 1 s."""
        m, ekf, state, xe = self._setup(backend)
        sensor = sensors.relative_position(m, 0.5)
        z = sensor.h(state.x, xe)
        want = ekf.step(state, np.full(5, 0.04), z, sensor, xe, P_EGO)
        for dt in (np.full((5, 3), 0.04)[:, 0], np.broadcast_to(0.04, (5,))):
            _same_update(ekf.step(state, dt, z, sensor, xe, P_EGO), want)
        one = Gaussian(np.broadcast_to(state.x[0], (5, 6)), np.broadcast_to(state.P[0], (5, 6, 6))).validated()
        full = Gaussian(np.repeat(state.x[:1], 5, axis=0), np.repeat(state.P[:1], 5, axis=0))
        _same_update(ekf.step(one, 0.04, z, sensor, xe, P_EGO), ekf.step(full, 0.04, z, sensor, xe, P_EGO))
        _same_update(ekf.update(one, z, sensor, xe, P_EGO), ekf.update(full, z, sensor, xe, P_EGO))
        np.testing.assert_array_equal(ekf.predict(one, 0.04, xe, P_EGO).P, ekf.predict(full, 0.04, xe, P_EGO).P)
        with pytest.raises(et.InputError, match="dt: expected a number of seconds"):
            ekf.predict(state, True, xe, P_EGO)
        # a deep copy or a concatenation of the kept broadcast: full C-order arrays, trusted as they are
        # (they came out Fortran-ordered and marked checked, so every call checked them again; review)
        for twin in (copy.deepcopy(one), Gaussian.concatenate([one, one])):
            assert twin.checked and twin.x.flags.c_contiguous and twin.P.flags.c_contiguous
            assert ekf.check_state(twin) is twin

    @pytest.mark.parametrize("backend", BACKENDS)
    def test_a_huge_innovation_covariance_keeps_a_finite_log_likelihood(self, backend):
        """Radar updates (m = 3) of covariances scaled by 1e105 and 1e210: det S (about 1e315 and
        1e630) is beyond double precision, its logarithm is not. The kernels took the log of the
        product of the Cholesky pivots, which overflowed at the first (every track left at its
        prior, "not finite", where the reference updates it), then of their square roots' product,
        which overflowed at the second (found by two reviews)."""
        m, ekf, state, xe = self._setup(backend)
        sensor = sensors.radar(m)
        z = sensor.h(state.x, xe) + 0.01
        for scale in (1e105, 1e210):
            huge = Gaussian(state.x, state.P * scale)
            got = ekf.update(huge, z, sensor, xe)
            assert np.all(got.status == 0) and np.all(np.isfinite(got.log_likelihood))
            _same_update(got, reference_step(ekf, huge, None, z, sensor, xe, update_only=True))

    def test_a_state_marked_checked_by_hand_is_validated_as_any_users(self):
        """``checked=True`` given to the constructor is dropped (only the filter's own estimates
        are trusted): a user's Gaussian so marked, with int64 entries, an extra dimension or a
        covariance that is not one, is validated as any user's state is."""
        m, ekf, state, xe = self._setup()
        sensor = sensors.relative_position(m, 0.5)
        z = sensor.h(state.x, xe)
        want = ekf.step(state, 0.04, z, sensor, xe, P_EGO)
        as_int = Gaussian(np.round(state.x).astype(np.int64), state.P, checked=True)
        assert not as_int.checked
        got = ekf.step(as_int, 0.04, z, sensor, xe, P_EGO)
        ref = ekf.step(Gaussian(np.round(state.x), state.P), 0.04, z, sensor, xe, P_EGO)
        np.testing.assert_array_equal(got.state.x, ref.state.x)
        assert not np.array_equal(got.state.x, want.state.x)  # (rounded: a different state, same path)
        with pytest.raises(et.InputError, match="state.P"):
            ekf.step(Gaussian(state.x, state.P[..., None], checked=True), 0.04, z, sensor, xe, P_EGO)
        with pytest.raises(et.InputError, match="state.x"):
            ekf.predict(Gaussian(state.x[:, :, None], state.P, checked=True), 0.04, xe, P_EGO)
        with pytest.raises(et.InputError, match="state.P"):
            ekf.predict(Gaussian(state.x, -np.array(state.P), checked=True), 0.04, xe, P_EGO)

    def test_a_trusted_state_is_still_typed_and_shaped_before_the_kernels(self):
        """The kernels are called past numba's type dispatch, which refused a wrong dtype or number
        of dimensions: even an estimate trusted inside the library (core.trusted) is validated
        when its arrays are not float64 of the filter's shapes (the same numbers, a clear error)."""
        m, ekf, state, xe = self._setup()
        sensor = sensors.relative_position(m, 0.5)
        z = sensor.h(state.x, xe)
        got = ekf.step(core.trusted(np.round(state.x).astype(np.int64), state.P), 0.04, z, sensor, xe, P_EGO)
        ref = ekf.step(Gaussian(np.round(state.x), state.P), 0.04, z, sensor, xe, P_EGO)
        np.testing.assert_array_equal(got.state.x, ref.state.x)
        with pytest.raises(et.InputError, match="state.P"):
            ekf.step(core.trusted(state.x, state.P[..., None]), 0.04, z, sensor, xe, P_EGO)
        with pytest.raises(et.InputError, match="state.x"):
            ekf.predict(core.trusted(state.x[:, :, None], state.P), 0.04, xe, P_EGO)

    def test_a_checked_state_with_an_equal_but_distinct_float64_dtype_is_not_validated_again(self, monkeypatch):
        """Arrays returned by numba functions loaded from its disk cache (the IMM's mixed estimates,
        frozen) carry a float64 dtype object of their own; an identity test alone sent every such
        state through the full validation (1000 covariance checks per study task). A pickled array
        has such a dtype too: read-only it is taken as checked, writable it is validated again."""
        import pickle

        from egotrack import validation

        _, ekf, state, xe = self._setup()
        x, P = pickle.loads(pickle.dumps((np.array(state.x), np.array(state.P))))
        assert x.dtype is not np.dtype(np.float64) and x.dtype == np.float64  # what this test is about
        want = ekf.predict(state, 0.04, xe, P_EGO)
        calls = []
        real = validation.covariance
        monkeypatch.setattr(validation, "covariance", lambda name, *a, **k: calls.append(name) or real(name, *a, **k))
        got = ekf.predict(core.trusted(x, P), 0.04, xe, P_EGO)  # writable: validated
        assert "state.P" in calls
        calls.clear()
        frozen_got = ekf.predict(core.frozen(x, P), 0.04, xe, P_EGO)
        assert "state.P" not in calls
        for g in (got, frozen_got):
            np.testing.assert_array_equal(g.x, want.x)
            np.testing.assert_array_equal(g.P, want.P)
        big_endian = core.trusted(x.astype(">f8"), P)  # equal values, not native float64: validated
        np.testing.assert_array_equal(ekf.predict(big_endian, 0.04, xe, P_EGO).x, want.x)

    def test_replace_and_copies_of_a_checked_state_keep_nothing_unchecked(self, monkeypatch):
        """``dataclasses.replace`` of the filter's estimate with new arrays gives a user's
        Gaussian (validated: a bad covariance is refused, naming it); ``copy.deepcopy`` and a
        pickle round trip give read-only copies that stay checked (not validated again), the
        original untouched. Before, replace kept the flag and a deepcopy's arrays were writable
        and still trusted: a covariance changed in place after the copy went in unchecked."""
        import copy
        import dataclasses
        import pickle

        from egotrack import validation

        _, ekf, state, xe = self._setup()
        est = ekf.predict(state, 0.04, xe, P_EGO)
        assert est.checked and not est.P.flags.writeable
        bad = np.array(est.P)
        bad[2, 0, 1] += 1.0  # no longer symmetric
        replaced = dataclasses.replace(est, P=bad)
        assert not replaced.checked
        with pytest.raises(et.InputError, match="state.P: covariance of track 2"):
            ekf.predict(replaced, 0.04, xe, P_EGO)
        want = ekf.predict(est, 0.04, xe, P_EGO)
        calls = []
        real = validation.covariance
        monkeypatch.setattr(validation, "covariance", lambda name, *a, **k: calls.append(name) or real(name, *a, **k))
        for twin, shares in ((copy.deepcopy(est), False), (pickle.loads(pickle.dumps(est)), False),
                             (copy.copy(est), True)):
            assert twin.checked and (twin.P is est.P) == shares
            assert not twin.x.flags.writeable and not twin.P.flags.writeable
            with pytest.raises(ValueError, match="read-only"):
                twin.P[0, 0, 0] = -1.0
            got = ekf.predict(twin, 0.04, xe, P_EGO)
            np.testing.assert_array_equal(got.x, want.x)
            np.testing.assert_array_equal(got.P, want.P)
        assert "state.P" not in calls
        # the filter's own covariance made writable again by hand and changed in place: validated
        edited = copy.deepcopy(est)
        edited.P.flags.writeable = True
        edited.P[1, 2, 2] = -1.0
        assert edited.checked
        with pytest.raises(et.InputError, match="state.P: covariance of track 1"):
            ekf.predict(edited, 0.04, xe, P_EGO)

    def test_the_ego_at_the_measurement_is_named_as_given(self):
        m, ekf, state, xe = self._setup()
        sensor = sensors.radar(m)
        z = sensor.h(state.x, xe)
        bad = xe.copy()
        bad[3, 2] = np.inf
        with pytest.raises(et.InputError, match=r"x_ego_z: non-finite entry inf for track 3"):
            ekf.step(state, 0.04, z, sensor, xe, P_EGO, x_ego_z=bad, P_ego_z=P_EGO)
        bad_pe = np.tile(P_EGO, (5, 1, 1))
        bad_pe[1, 2, 2] = np.inf
        with pytest.raises(et.InputError, match=r"P_ego_z: covariance of track 1 has non-finite entries"):
            ekf.step(state, 0.04, z, sensor, xe, P_EGO, x_ego_z=xe, P_ego_z=bad_pe)
        with pytest.raises(et.InputError, match=r"x_ego: non-finite entry inf for track 3"):  # no x_ego_z: x_ego
            ekf.step(state, 0.04, z, sensor, bad, P_EGO)
        for s in (sensor, sensors.relative_position(m, 0.5)):  # P_ego_z alone was dropped silently (review)
            with pytest.raises(et.InputError, match=r"P_ego_z: given without x_ego_z"):
                ekf.step(state, 0.04, s.h(state.x, xe), s, xe, P_EGO, P_ego_z=10 * P_EGO)

    @pytest.mark.parametrize("backend", BACKENDS)
    def test_a_bad_measurement_is_refused_also_where_the_prediction_is_not_finite(self, backend):
        """The kernels report a prediction that is not finite (status 3) before the measurement's
        own fault; the call is refused all the same, and nothing changes."""
        m, ekf, state, xe = self._setup(backend)
        sensor = sensors.relative_position(m, 0.5)
        z = sensor.h(state.x, xe)
        huge = state.x.copy()
        huge[0, 4] = 1e300  # speed: the prediction overflows
        start = Gaussian(huge, state.P)
        bad_z = z.copy()
        bad_z[0, 1] = np.nan
        with pytest.raises(et.InputError, match="z: non-finite measurement for track 0"):
            ekf.step(start, 0.04, bad_z, sensor, xe, P_EGO)
        with pytest.warns(FilterWarning, match="track 0"):  # masked off: no fault of the caller's
            ekf.step(start, 0.04, bad_z, sensor, xe, P_EGO, mask=np.array([False, True, True, True, True]))
        np.testing.assert_array_equal(start.x, huge)

    @pytest.mark.parametrize("backend", BACKENDS)
    def test_a_bad_ego_sequence_is_named_by_step_and_track(self, backend):
        m, ekf, state, xe = self._setup(backend)
        sensor = sensors.relative_position(m, 0.5)
        k, n = 4, 3
        start = Gaussian(state.x[:n], state.P[:n])
        z = np.tile(sensor.h(start.x, xe[:n]), (k, 1, 1))
        ego, pe = np.tile(xe[0], (k, n, 1)), np.tile(P_EGO, (k, n, 1, 1))
        bad_x, bad_p = ego.copy(), pe.copy()
        bad_x[2, 1, 4] = np.nan
        bad_p[3, 2, 5, 5] = -1.0
        imm = InteractingMultipleModel([ekf, ekf], [[0.9, 0.1], [0.1, 0.9]], [0.5, 0.5])
        for run in (lambda **kw: run_filter(ekf, start, np.full(k, 0.04), z, sensor, **kw),
                    lambda **kw: imm.run(imm.initial_state(start), np.full(k, 0.04), z, sensor, **kw)):
            with pytest.raises(et.InputError, match=r"x_ego: non-finite entry nan at step 2, track 1 \(index \(2, 1"):
                run(x_ego=bad_x, P_ego=pe)
            with pytest.raises(et.InputError, match="P_ego: covariance at step 3, track 2 is not positive semi-def"):
                run(x_ego=ego, P_ego=bad_p)
            with pytest.raises(et.InputError, match=r"P_ego: expected one entry per step and track, shape \(4, 3, "):
                run(x_ego=ego, P_ego=pe[:, :2])

    @pytest.mark.parametrize("backend", BACKENDS)
    def test_a_radar_update_at_range_zero_leaves_the_track_at_its_prior_in_both_backends(self, backend):
        """The reproducer of issue 13 item 5: target at range 0, the azimuth and range rate are
        0/0. The fused kernel reports it (S not positive definite or non-finite result), keeps the
        prior, and the next predict accepts the state (nothing NaN was marked checked)."""
        m = et.relative_model("C", backend=backend)
        ekf = relative_ekf(m, np.diag([1.0, 25, 1, 25]))
        xe = [[0, 0, 0, 0.05, 10, 0.2]]
        prior = Gaussian(np.zeros((1, 6)), np.eye(6)[None])
        with pytest.warns(FilterWarning, match="track 0"):
            u = ekf.update(prior, [[1.0, 0, 0]], sensors.radar(m), x_ego=xe)
        assert not np.isnan(u.state.x).any() and u.status[0] != 0 and list(u.rejected) == [0]
        np.testing.assert_array_equal(u.state.x, prior.x)
        np.testing.assert_array_equal(u.state.P, prior.P)
        assert np.isnan(u.nis[0])
        nxt = ekf.predict(u.state, 0.04, xe, P_EGO)
        assert np.all(np.isfinite(nxt.x)) and np.all(np.isfinite(nxt.P))

    @pytest.mark.parametrize("backend", BACKENDS)
    def test_a_fused_step_that_cannot_update_keeps_the_prediction(self, backend):
        """A measured track whose update fails (radar at range 0) keeps its *prediction* in a
        fused step, exactly as predict then update does; the other tracks are updated."""
        m = et.relative_model("C", backend=backend)
        ekf = relative_ekf(m, np.diag([1.0, 25, 1, 25]))
        xe = np.array([[0, 0, 0, 0.0, 0.0, 0.0]] * 2)
        start = Gaussian(np.array([np.zeros(6), [20.0, 1, 0, 0, 5, 0]]), np.array([np.eye(6), np.eye(6)]))
        radar = sensors.radar(m)
        z = np.array([[1.0, 0, 0], radar.h(start.x[1:], xe[1:])[0]])
        with pytest.warns(FilterWarning, match="track 0"):
            fused = ekf.step(start, 0.5, z, radar, xe, P_EGO)
        with pytest.warns(FilterWarning, match="track 0"):
            apart = ekf.update(ekf.predict(start, 0.5, xe, P_EGO), z, radar, xe, P_EGO)
        pred = ekf.predict(start, 0.5, xe, P_EGO)
        assert list(fused.rejected) == [0] and fused.status[1] == 0
        np.testing.assert_array_equal(fused.state.x[0], pred.x[0])
        np.testing.assert_array_equal(fused.state.P[0], pred.P[0])
        assert np.all(np.diagonal(fused.state.P[0]) >= np.diagonal(start.P[0]))  # it grew over the step
        _close(fused.state.x, apart.state.x, "x")
        _close(fused.state.P, apart.state.P, "P")

    @pytest.mark.parametrize("backend", BACKENDS)
    def test_an_S_that_is_not_positive_definite_is_handled_the_same_way_in_both_backends(self, backend):
        """A prior covariance with a tiny negative eigenvalue (inside the PSD check's tolerance) and a
        very precise sensor of that component: S < 0. Both backends report status 1 and keep the
        prior (NumPy's solve used to raise LinAlgError, numba to give NaN)."""
        from egotrack.symbolic.models import CTRA

        ekf = global_ekf("ctra", np.diag(PAPER_CTRA_NOISE), backend=backend)
        xs, _ = CTRA.symbols()
        precise = sensors.compile_sensor("acceleration", ("a",), [xs[5]], list(xs), [], np.array([[1e-12]]),
                                         state_space=CTRA.key())
        P_bad = np.diag([1e6, 1.0, 1.0, 1.0, 1.0, -1e-4])  # -1e-4 / 1e6 = -1e-10: accepted as PSD
        state = Gaussian(np.array([[0, 0, 0, 0, 10.0, 0.1], [0, 0, 0, 0, 12.0, 0.1]]), np.array([P_bad, np.eye(6)]))
        with pytest.warns(FilterWarning, match="track 0: innovation covariance S is not positive definite"):
            u = ekf.update(state, [[0.2], [0.2]], precise)
        assert list(u.status) == [1, 0]
        np.testing.assert_array_equal(u.state.x[0], state.x[0])
        np.testing.assert_array_equal(u.state.P[0], P_bad)
        assert np.isfinite(u.state.x[1]).all() and u.state.x[1, 5] != 0.1


def test_ego_estimator_initial_state_checks_its_measurement():
    """Issue 13 item 9: a 1-D or wrong-width z used to raise IndexError."""
    est = EgoEstimator()
    with pytest.raises(et.InputError, match=r"z: expected shape \(N, 4\)"):
        est.initial_state([0.05, 15.0, 0.1, 0.7])
    with pytest.raises(et.InputError, match=r"z: expected shape \(N, 4\)"):
        est.initial_state([[0.05, 15.0]])
    with pytest.raises(et.InputError, match="non-finite"):
        est.initial_state([[0.05, np.nan, 0.1, 0.7]])
    with pytest.raises(et.InputError, match="speed_sigma"):
        est.initial_state([[0.05, 15.0, 0.1, 0.7]], speed_sigma=0)
    start = est.initial_state([[0.05, 15.0, 0.1, 0.7]])
    np.testing.assert_allclose(start.x, [[0, 0, 0, 0.05, 15.0, 0.1]])


def test_run_filter_with_no_steps_is_an_input_error_and_one_step_is_the_start():
    """Issue 13 item 9: K = 0 used to raise IndexError."""
    from egotrack.filters import run_filter

    m, ekf = _filter("C", "numba")
    sensor = sensors.relative_position(m, 0.5)
    start = _states(m, 3, np.random.default_rng(2))
    ego = np.tile([0.0, 0, 0, 0.05, 15, 0], (1, 3, 1))
    with pytest.raises(et.InputError, match="at least one step"):
        run_filter(ekf, start, np.zeros(0), np.zeros((0, 3, 2)), sensor, x_ego=ego[:0], P_ego=np.zeros((0, 3, 6, 6)))
    hist = run_filter(ekf, start, [0.04], np.zeros((1, 3, 2)), sensor, x_ego=ego, P_ego=np.tile(P_EGO, (1, 3, 1, 1)))
    np.testing.assert_array_equal(hist.x[0], start.x)
    assert np.all(np.isnan(hist.nis))


def test_a_step_of_1e5_s_is_refused_before_it_can_break_the_covariance():
    """Issue 13 item 5: dt of 1e5-1e10 s made the filter's own P fail its PSD check later."""
    m, ekf = _filter("C", "numba")
    start = _states(m, 2, np.random.default_rng(3))
    ego = np.tile([0.0, 0, 0, 0.05, 15, 0], (2, 1))
    for dt in (1e5, 1e10):
        with pytest.raises(et.InputError, match=r"dt: time steps must be finite, > 0 and <= 1000 s"):
            ekf.predict(start, dt, ego, P_EGO)
    ok = ekf.predict(start, 1000.0, ego, P_EGO)  # the bound itself is still a (very long) prediction
    assert np.all(np.isfinite(ok.P))
