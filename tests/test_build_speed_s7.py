"""Build-stage speed edits (issue #4, session 7) give the floats of the code they replace, bit for bit.

Each replaced routine is kept here in its earlier form (the reference) and compared with the library's on
inputs chosen to reach every branch: the "linear" IMU preintegration with its per-block segment cache, the clock
factor's scalar fast path, the keyword double insert, the IMU-rate NHC container (shared Rodrigues / right
Jacobian, written-out cross product, unstacked single-epoch samples), the vectorised immobility verdicts, the
decision log's pending rows and the cycle-slip detector's helpers.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

import factors.motion as fm
import factors.vehicle as fv
from fgo_nav import cycle_slip as cs
from fgo_nav.decision_log import DecisionLog
from fgo_nav.immobility import ImmobilityParams
from fgo_nav.records import (
    ARC_CONTINUE,
    ARC_CONTINUE_FLOAT,
    ARC_NEW,
    ImuData,
    MotionPrediction,
    SlipDecision,
)

ORIGIN = np.array([4.0e6, 1.0e6, 4.8e6])


def _bits(*arrays) -> bytes:
    return b"".join(np.ascontiguousarray(np.asarray(a, float)).tobytes() for a in arrays)


# --------------------------------------------------------------------------------------------------
# factors.motion.preintegrate, "linear"
def _preintegrate_ref(pim, t_s, accel, gyro, t0_s, t1_s):
    """The "linear" branch as it was (vectorised per call, np.cross)."""
    j0 = max(int(np.searchsorted(t_s, t0_s, side="right")) - 1, 0)
    j1 = min(int(np.searchsorted(t_s, t1_s, side="left")), len(t_s))
    if j1 <= j0:
        return 0
    t_s = np.asarray(t_s, float)
    ta = np.maximum(t_s[j0:j1], t0_s)
    nxt = np.append(t_s[j0 + 1:j1 + 1], t1_s) if j1 >= len(t_s) else t_s[j0 + 1:j1 + 1]
    tb = np.minimum(nxt, t1_s)
    dts = tb - ta
    keep = np.flatnonzero(dts > 1e-9)
    idx = j0 + keep
    has_next = idx + 1 < len(t_s)
    nx = np.minimum(idx + 1, len(t_s) - 1)
    span = np.where(has_next, t_s[nx] - t_s[idx], 1.0)
    frac = np.where(has_next, (0.5 * (ta[keep] + tb[keep]) - t_s[idx]) / span, 0.0)[:, None]
    acc = np.asarray(accel, float)
    gyr = np.asarray(gyro, float)
    a_seg = acc[idx] + frac * (acc[nx] - acc[idx])
    w_seg = gyr[idx] + frac * (gyr[nx] - gyr[idx])
    b = pim.biasHat()
    a_seg = a_seg + 0.5 * dts[keep, None] * np.cross(w_seg - b.gyroscope(), a_seg - b.accelerometer())
    for a_j, w_j, dt_j in zip(a_seg, w_seg, dts[keep]):
        pim.integrateMeasurement(a_j, w_j, float(dt_j))
    return int(keep.size)


def _pim_state(pim) -> bytes:
    return _bits(pim.deltaPij(), pim.deltaVij(), pim.deltaRij().matrix(), pim.preintMeasCov(), [pim.deltaTij()])


def _both(prm, bias, t, acc, gyr, t0, t1):
    out = []
    for f in (_preintegrate_ref, lambda *a: fm.preintegrate(*a, interp="linear")):
        pim = gtsam.PreintegratedCombinedMeasurements(prm, bias)
        n = f(pim, t, acc, gyr, t0, t1)
        out.append((n, _pim_state(pim)))
    return out


def test_linear_preintegration_equals_the_per_call_formulas():
    prm = fm.imu_params(fm.ImuNoise(), ORIGIN)
    rng = np.random.default_rng(7)
    n_cut = 0
    for kind in range(6):
        n = 250
        if kind == 0:       # epochs on samples (the simulated campaigns)
            t = 1.4e9 + np.arange(n) * 0.01
        elif kind == 1:     # irregular samples: intervals cut inside samples
            t = 100.0 + np.cumsum(rng.uniform(0.005, 0.015, n))
        elif kind == 2:     # repeated time stamps
            t = 100.0 + np.sort(np.round(rng.uniform(0.0, n * 0.01, n), 2))
        elif kind == 3:     # a NaN time: the generic code
            t = 100.0 + np.arange(n) * 0.01
            t[100] = np.nan
        elif kind == 4:     # times through zero (numpy's maximum picks a signed zero)
            t = np.arange(n) * 0.01 - 1.0
        else:
            t = 50.0 + np.arange(n) * 0.01
        acc = rng.normal(size=(n, 3)) + [0.0, 0.0, 9.8]
        gyr = 0.1 * rng.normal(size=(n, 3))
        acc[30] = [np.nan, 0.0, -0.0]
        bias = gtsam.imuBias.ConstantBias(rng.normal(0, 0.1, 3), rng.normal(0, 0.01, 3))
        tf = t[np.isfinite(t)]
        cases = [(tf[10], tf[60]), (tf[10] + 1e-3, tf[60] - 2e-3), (tf[0] - 1.0, tf[5]), (tf[-20], tf[-1] + 3.0),
                 (tf[40] + 1e-4, tf[40] + 2e-4), (tf[40], tf[40]), (0.0, tf[30]), (tf[-1] + 1.0, tf[-1] + 2.0)]
        cases += [tuple(np.sort(rng.uniform(tf[0] - 0.2, tf[-1] + 0.2, 2))) for _ in range(12)]
        for t0, t1 in cases:
            ref, new = _both(prm, bias, t, acc, gyr, t0, t1)
            assert ref == new, (kind, t0, t1)
            n_cut += ref[0]
    assert n_cut > 1000


def test_segment_cache_follows_arrays_written_in_place_and_other_logs():
    prm = fm.imu_params(fm.ImuNoise(), ORIGIN)
    rng = np.random.default_rng(8)
    t = 1.0e9 + np.arange(6000) * 0.01
    acc = rng.normal(size=(6000, 3))
    gyr = 0.1 * rng.normal(size=(6000, 3))
    other = (t + 0.004, acc[::-1].copy(), gyr[::-1].copy())
    bias = gtsam.imuBias.ConstantBias()
    for k, (t0, t1) in enumerate(zip(t[::100][:-1], t[::100][1:])):
        if k % 7 == 3:
            acc[int(np.searchsorted(t, t0)) + 5] += 0.25      # the samples of the coming interval change
        assert _both(prm, bias, t, acc, gyr, t0, t1)[0] == _both(prm, bias, t, acc, gyr, t0, t1)[1]
        if k % 11 == 0:     # another log in between
            r, n = _both(prm, bias, *other, t0, t1)
            assert r == n
    # the cache really serves the interior segments (and only the interior ones)
    fm._BLOCK[0] = None
    pim = gtsam.PreintegratedCombinedMeasurements(prm, bias)
    fm.preintegrate(pim, t, acc, gyr, t[200], t[300], interp="linear")
    blk = fm._BLOCK[0]
    assert blk is not None and blk.b0 <= 200 and blk.b1 >= 300
    acc[250] += 1.0
    assert not blk.covers(t, acc, gyr, 200, 300)


def test_hold_preintegration_unchanged():
    prm = fm.imu_params(fm.ImuNoise(), ORIGIN)
    rng = np.random.default_rng(9)
    t = np.cumsum(rng.uniform(0.005, 0.015, 300))
    acc, gyr = rng.normal(size=(300, 3)), 0.1 * rng.normal(size=(300, 3))
    ref = gtsam.PreintegratedCombinedMeasurements(prm)
    t0, t1 = t[10] + 1e-3, t[200] - 1e-3
    for j in range(300):
        ta, tb = max(t[j], t0), min(t[j + 1] if j + 1 < len(t) else t1, t1)
        if tb - ta > 1e-9:
            ref.integrateMeasurement(acc[j], gyr[j], tb - ta)
    pim = gtsam.PreintegratedCombinedMeasurements(prm)
    fm.preintegrate(pim, t, acc, gyr, t0, t1, interp="hold")
    assert _pim_state(pim) == _pim_state(ref)


# --------------------------------------------------------------------------------------------------
# factors.motion: clock factor fast path, keyword double insert
def _factor_bits(f, vals) -> bytes:
    a, b = f.linearize(vals).jacobian()
    a2, b2 = f.toJacobian().jacobian()
    return _bits(a, b, a2, b2, [f.error(vals)])


def test_clock_factor_fast_path_equals_the_generic_linear_factor():
    from gtsam.symbol_shorthand import C, D

    rng = np.random.default_rng(10)
    for trial in range(300):
        dt = float(rng.choice([0.1, 1.0, 2.0]))
        cov = fm.clock_process_noise(dt) * float(rng.choice([1.0, 1e6]))
        keys = (C(trial), D(trial), C(trial + 1), D(trial + 1))
        lp = gtsam.Values()
        for k, x in zip(keys, rng.normal(0, [1e-3, 1e-8, 1e-3, 1e-8]) * rng.choice([0.0, 1.0, 1e5])):
            lp.insert(k, float(x))
        vals = gtsam.Values()
        for k in keys:
            vals.insert(k, float(rng.normal(0, 1e-3)))
        fast = fm.clock_factor(*keys, dt, cov, lp)
        a = fm.whitening(cov) @ np.array([[-1.0, -dt, 1.0, 0.0], [0.0, -1.0, 0.0, 1.0]])
        generic = fm.linear_factor([(k, a[:, [j]]) for j, k in enumerate(keys)], np.zeros(2), lp)
        assert _factor_bits(fast, vals) == _factor_bits(generic, vals)
        assert _factor_bits(fast, lp) == _factor_bits(generic, lp)


def test_insert_double_is_a_double():
    v = gtsam.Values()
    fm.insert_double(v, 11, np.float64(2.5))
    assert v.atDouble(11) == 2.5
    with pytest.raises(RuntimeError):
        v.atVector(11)
    with pytest.raises(RuntimeError, match="already exists"):
        fm.insert_double(v, 11, 1.0)
    ref = gtsam.Values()
    ref.insert(11, 2.5)
    assert v.equals(ref, 1e-300)
    dv = fm.double_values([(12345, -3.25), (11, 1.0)])
    assert dv.atDouble(12345) == -3.25 and dv.atDouble(11) == 1.0


# --------------------------------------------------------------------------------------------------
# factors.vehicle: the IMU-rate NHC
def _skew_ref(u):
    u = np.asarray(u, float)
    out = np.zeros(u.shape + (3,))
    out[..., 0, 1] = -u[..., 2]
    out[..., 0, 2] = u[..., 1]
    out[..., 1, 0] = u[..., 2]
    out[..., 1, 2] = -u[..., 0]
    out[..., 2, 0] = -u[..., 1]
    out[..., 2, 1] = u[..., 0]
    return out


def _rodrigues_ref(phi):
    th = np.linalg.norm(phi, axis=-1)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ths)) / ths ** 2)
    K = _skew_ref(phi)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def _right_jacobian_ref(phi):
    th = np.linalg.norm(phi, axis=-1)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ths)) / ths ** 2)
    b = np.where(small, 1.0 / 6.0 - th ** 2 / 120.0, (ths - np.sin(ths)) / ths ** 3)
    K = _skew_ref(phi)
    return np.eye(3) - a[..., None, None] * K + b[..., None, None] * (K @ K)


def _rate_eval_ref(R, v, db, tau, Q, P, U, G, omega, gravity_mps2, SM, lever):
    g = np.array([0.0, 0.0, -gravity_mps2])
    wv = v[:, None, :] - g * tau[..., None]
    Rt_w = wv @ R
    Qs = np.swapaxes(Q, -1, -2)
    K = Qs @ P
    dba = db[:, None, :3, None]
    dbg = db[:, None, 3:, None]
    phi = -(K @ dbg)[..., 0]
    E = _rodrigues_ref(phi)
    Qt = E @ Qs
    z = Rt_w - U + (P @ dba)[..., 0] + (G @ dbg)[..., 0]
    y = (Qt @ z[..., None])[..., 0]
    qz = (Qs @ z[..., None])[..., 0]
    dEy = E @ _skew_ref(qz) @ _right_jacobian_ref(phi) @ K
    y_pt = y + np.cross(omega - db[:, None, 3:], lever)
    err = y_pt @ SM.T
    SMQt = SM @ Qt
    H_rot = SMQt @ _skew_ref(Rt_w)
    H_vel = SMQt @ np.swapaxes(R, -1, -2)[:, None]
    H_ba = SMQt @ P
    H_bg = SM @ dEy + SMQt @ G + (SM @ _skew_ref(lever))
    return err, H_rot, H_vel, np.concatenate([H_ba, H_bg], axis=-1), y


def _imu(seed=11, n=3000):
    rng = np.random.default_rng(seed)
    t = 1.0e9 + np.arange(n) * 0.01
    acc = np.c_[0.5 * np.sin(t / 3.0), 0.2 * np.cos(t / 5.0), np.full(n, -9.8)] + 0.05 * rng.normal(size=(n, 3))
    gyr = np.c_[0.01 * np.sin(t / 2.0), 0.02 * np.cos(t / 7.0), 0.2 * np.sin(t / 11.0)] + 1e-3 * rng.normal(size=(n, 3))
    return ImuData(t, acc, gyr)


def test_nhc_rate_container_equals_the_stacked_reference():
    rng = np.random.default_rng(12)
    imu = _imu()
    te = imu.t_gps_s[0] + np.arange(1.0, 29.0)
    smp = fv.nhc_rate_samples(imu, te[:-1], te[1:], 10.0, rng.normal(0, [0.02] * 3 + [1e-3] * 3))
    phi = np.concatenate([rng.normal(0, 1, (20, 3, 3)), rng.normal(0, 1e-9, (20, 3, 3)), rng.normal(0, 1e-7, (20, 3, 3))])
    phi[0, 1, 2] = np.nan
    phi[1, 0, 0] = -0.0
    E, J = fv._rodrigues_and_jr(phi)
    assert _bits(E, J, fv._skew_nd(phi)) == _bits(_rodrigues_ref(phi), _right_jacobian_ref(phi), _skew_ref(phi))
    for k, s in enumerate(smp):
        rot = gtsam.Rot3.RzRyRx(*rng.normal(0, 0.3, 3)).matrix()
        vel = rng.normal(0, 8.0, 3)
        fv.nhc_rate_set_sigmas(s, rot, vel)
        bias = rng.normal(0, [0.05] * 3 + [3e-3] * 3) if k % 3 else s.bias_ref.copy()
        M = np.eye(3) if k % 2 else gtsam.Rot3.RzRyRx(*rng.normal(0, 0.05, 3)).matrix()
        lever = rng.normal(0, 1, 3) if k % 4 else np.zeros(3)
        # the library's single-epoch path
        stk = fv._stack_one(s)
        R12, d = fv._rate_whitened(rot[None], vel[None], bias[None] - stk["bref"], stk, 9.79, M[1:3], lever)
        # the earlier one: padded stack, reference evaluation, QR folding
        ref = fv._stack_samples([s])
        err, Hr, Hv, Hb, _ = _rate_eval_ref(rot[None], vel[None], bias[None] - ref["bref"], ref["tau"], ref["Q"],
                                           ref["P"], ref["U"], ref["G"], ref["omega"], 9.79, M[1:3], lever)
        A = np.concatenate([Hr, Hv, Hb], axis=-1) * ref["w"][..., None]
        m = ref["w"].shape[1]
        r12, dd = fv._compress(A.reshape(1, 2 * m, 12), (-err * ref["w"]).reshape(1, 2 * m))
        assert _bits(R12, d) == _bits(r12, dd), k
    # and the batched evaluation of all epochs (relinearize_nhc)
    stk = fv._stack_samples(smp)
    n = len(smp)
    R = np.array([gtsam.Rot3.RzRyRx(*rng.normal(0, 0.3, 3)).matrix() for _ in range(n)])
    v, db = rng.normal(0, 5, (n, 3)), rng.normal(0, 1e-3, (n, 6))
    lever = np.array([0.3, -0.2, 0.9])
    got = fv._rate_eval(R, v, db, stk["tau"], stk["Q"], stk["P"], stk["U"], stk["G"], stk["omega"], 9.8,
                        np.eye(3)[1:3], lever)
    assert _bits(*got) == _bits(*_rate_eval_ref(R, v, db, stk["tau"], stk["Q"], stk["P"], stk["U"], stk["G"],
                                                stk["omega"], 9.8, np.eye(3)[1:3], lever))


def test_stack_one_falls_back_for_unusual_samples():
    imu = _imu(13, 600)
    s = fv.nhc_rate_samples(imu, [imu.t_gps_s[0] + 1.0], [imu.t_gps_s[0] + 2.0], 10.0)[0]
    s.sigmas = np.full((len(s), 2), 0.1)
    ref = fv._stack_samples([s])
    got = fv._stack_one(s)
    assert all(_bits(got[k]) == _bits(ref[k]) and got[k].shape == ref[k].shape for k in ref)
    s.Q = np.asfortranarray(s.Q)        # another layout: the padded copy again
    assert fv._stack_one(s)["Q"].flags.c_contiguous and _bits(fv._stack_one(s)["Q"]) == _bits(ref["Q"])


def test_vectorised_immobility_verdicts_equal_the_epoch_by_epoch_ones():
    rng = np.random.default_rng(14)
    n = 6000
    t = 2.0e9 + np.arange(n) * 0.01
    acc = np.c_[np.zeros(n), np.zeros(n), np.full(n, -9.8)]
    moving = (np.arange(n) // 700) % 2 == 0
    acc[moving] += rng.normal(0, 0.5, (moving.sum(), 3))
    acc[~moving] += rng.normal(0, 0.005, ((~moving).sum(), 3))
    imu = ImuData(t, acc, np.zeros((n, 3)))
    te = t[0] + np.arange(0.0, 59.0, 0.5)
    for params in (ImmobilityParams(sigma_acc0_mps2=0.01), ImmobilityParams(acc_std_mode="axis", window_s=2.0)):
        plain = fv.VehicleConstraintProvider(immobility=params)
        table = fv.VehicleConstraintProvider(immobility=params)
        table.epoch_times_s = te
        a = [plain._imu_still(imu, float(x)) for x in te]
        b = [table._imu_still(imu, float(x)) for x in te]
        assert a == b and 10 < sum(a) < len(a) - 10
        assert table._still_table is not None and len(table._still_table[3]) == len(te)
        # a time that is not an epoch of the campaign: computed as before
        assert table._imu_still(imu, float(te[7]) + 0.25) == plain._imu_still(imu, float(te[7]) + 0.25)


# --------------------------------------------------------------------------------------------------
# fgo_nav.decision_log: pending rows
def test_decision_log_pending_rows_read_back_at_any_time(monkeypatch):
    import fgo_nav.decision_log as dl

    monkeypatch.setattr(dl, "_FLUSH_ROWS", 7)
    rng = np.random.default_rng(15)
    log, ref = DecisionLog(), []
    for j in range(120):
        dec = {}
        for s in range(int(rng.integers(0, 9))):
            u = rng.random()
            d = (SlipDecision() if u < 0.6 else SlipDecision(ARC_CONTINUE, float(rng.integers(-3, 4)), 2e-8, True, True)
                 if u < 0.8 else SlipDecision(ARC_CONTINUE_FLOAT, float(rng.normal()), 900.0, True, lli=True)
                 if u < 0.95 else SlipDecision(ARC_NEW, 0.0, math.inf, bool(u < 0.97), lli=True))
            dec[(f"G{s:02d}", "L1" if s % 2 else "L2")] = d
        log.append(1.0e9 + j, dec)
        ref.append((1.0e9 + j, dec))
        if j % 13 == 0:     # reads in between see everything appended so far
            assert log[j] == ref[j] and list(log) == ref
    assert list(log) == ref and log[-1] == ref[-1] and log[3:9] == ref[3:9]
    assert log.nbytes > 0 and not any(log._pend)


# --------------------------------------------------------------------------------------------------
# fgo_nav.cycle_slip helpers
def _prior_rows_ref(pred):
    dx = np.asarray(pred.delta_pos_ecef_m, float).reshape(3)
    cov = np.asarray(pred.cov_delta_pos_m2, float).reshape(3, 3)
    if not (np.isfinite(dx).all() and np.isfinite(cov).all()):
        return None, None
    try:
        lo = np.linalg.cholesky(0.5 * (cov + cov.T))
    except np.linalg.LinAlgError:
        return None, None
    wi = np.linalg.inv(lo)
    a = np.zeros((3, 4))
    a[:, :3] = wi
    y = wi @ dx
    if pred.delta_clock_m is not None and pred.var_delta_clock_m2 is not None and pred.var_delta_clock_m2 > 0 \
            and math.isfinite(pred.delta_clock_m):
        s = math.sqrt(pred.var_delta_clock_m2)
        a = np.vstack([a, [0.0, 0.0, 0.0, 1.0 / s]])
        y = np.concatenate([y, [pred.delta_clock_m / s]])
    return a, y


def test_cycle_slip_helpers_equal_their_earlier_forms():
    rng = np.random.default_rng(16)
    for k in range(200):
        c = rng.normal(size=(3, 3))
        clock = [(None, None), (0.3, 4e-4), (0.3, 0.0), (math.nan, 1.0), (-1.5, 2.0)][k % 5]
        pred = MotionPrediction(rng.normal(0, 1, 3), c @ c.T + 1e-3 * np.eye(3), *clock)
        a, y = cs._prior_rows(pred)
        ra, ry = _prior_rows_ref(pred)
        assert a.shape == ra.shape and _bits(a, y) == _bits(ra, ry)
    assert cs._prior_rows(MotionPrediction(np.full(3, np.nan), np.eye(3))) == (None, None)
    u = rng.normal(size=(9, 3))
    assert _bits(cs._with_ones(u)) == _bits(np.hstack([u, np.ones((9, 1))]))
    side = cs._Side.new(5)
    assert side.action.dtype == np.full(5, cs._NEW).dtype and (side.action == cs._NEW).all()
    assert side.var.dtype == np.float64 and np.isinf(side.var).all()


def test_variance_factor_follows_every_new_record():
    det = cs.CycleSlipDetector(cs.CycleSlipParams(repair_variance_window=12))
    rng = np.random.default_rng(17)
    seen = []
    for k in range(40):
        det._record_variance("rover", rng.normal(0, 0.5 + k / 80.0, 6), 6.0)
        got = det.variance_factor("rover")
        h = det._vf_hist["rover"]
        expect = 1.0 if len(h) < 10 else float(np.clip(sum(c for c, _ in h) / sum(d for _, d in h),
                                                       *det.params.repair_variance_bounds))
        assert got == expect and det.variance_factor("rover") == got
        seen.append(got)
    assert len(set(seen)) > 20      # the history window moves on: the factor changes, memo or not


def _combine_ref(det, keys, out_mask, rover, base):
    """The channel-by-channel combination as it was."""
    p = det.params
    out = {}
    r_act, r_slip, r_var, r_det, r_rep, r_lli = (np.asarray(x).tolist() for x in (
        rover.action, rover.slip, rover.var, rover.detected, rover.repaired, rover.lli))
    if base is not None:
        b_act, b_slip, b_var, b_det, b_rep, b_lli = (np.asarray(x).tolist() for x in (
            base.action, base.slip, base.var, base.detected, base.repaired, base.lli))
    for i in np.flatnonzero(out_mask).tolist():
        act, slip, var = int(r_act[i]), float(r_slip[i]), float(r_var[i])
        det, rep, lli_f = bool(r_det[i]), bool(r_rep[i]), bool(r_lli[i])
        if base is not None:
            act = max(act, int(b_act[i]))
            slip -= float(b_slip[i])
            var += float(b_var[i])
            det |= bool(b_det[i])
            rep |= bool(b_rep[i])
            lli_f |= bool(b_lli[i])
        if act == cs._NEW:
            slip, var = 0.0, math.inf
        elif act == cs._FLOAT:
            var = max(var, p.float_sigma2_cyc2)
        out[keys[i]] = SlipDecision(cs._ACTION[act], slip, var, det, rep and act == cs._CONT, lli_f)
    return out


def _random_side(rng, n):
    s = cs._Side.new(n)
    s.action[:] = rng.integers(0, 3, n)
    s.slip[:] = np.where(rng.random(n) < 0.5, 0.0, rng.normal(0, 3, n))
    s.var[:] = rng.choice([1e-8, 900.0, 0.3, np.inf, np.nan], n)
    s.detected[:] = rng.random(n) < 0.3
    s.repaired[:] = rng.random(n) < 0.3
    s.lli[:] = rng.random(n) < 0.2
    return s


def test_combined_decisions_equal_the_channel_by_channel_ones():
    rng = np.random.default_rng(18)
    det = cs.CycleSlipDetector(cs.CycleSlipParams(float_sigma2_cyc2=1.0))
    for trial in range(200):
        n = int(rng.integers(0, 25))
        keys = [(f"G{j:02d}", "L1") for j in range(n)]
        mask = rng.random(n) < 0.8
        rover = _random_side(rng, n)
        base = _random_side(rng, n) if trial % 3 else None
        before = dict(det.stats)
        got = det._combine(keys, mask, rover, base)
        ref = _combine_ref(det, keys, mask, rover, base)
        assert list(got) == list(ref)
        assert all(_bits(g.slip_cycles, g.sigma2_cyc2) == _bits(r.slip_cycles, r.sigma2_cyc2) and
                   (g.action, g.detected, g.repaired_integer, g.lli) == (r.action, r.detected, r.repaired_integer, r.lli)
                   and type(g.detected) is bool and type(g.slip_cycles) is float for g, r in zip(got.values(), ref.values()))
        sel = np.flatnonzero(mask)
        assert det.stats["rover_slips_detected"] - before["rover_slips_detected"] == int(rover.detected[sel].sum())
        if base is not None:
            assert (det.stats["base_slips_detected"] - before["base_slips_detected"]
                    == int(base.detected[sel].sum()))


def test_nhc_rate_cache_keeps_the_sample_interval_and_the_samples():
    imu = _imu(19, 4000)
    te = imu.t_gps_s[0] + np.arange(1.0, 38.0)
    cache = fv.NhcRateCache(imu, 10.0, chunk=8)
    cache.t_epochs = te
    bias = np.r_[0.01, -0.02, 0.03, 1e-4, -2e-4, 3e-4]
    for t0, t1 in zip(te[:-1], te[1:]):
        got = cache.get(float(t0), float(t1), bias)
        ref = fv.nhc_rate_samples(imu, [t0], [t1], 10.0, cache.bias_ref)[0]     # the interval computed here
        assert _bits(got.tau_s, got.Q, got.P, got.U, got.G, got.omega_radps) == _bits(
            ref.tau_s, ref.Q, ref.P, ref.U, ref.G, ref.omega_radps)
    assert cache.dt_imu_s == float(np.median(np.diff(imu.t_gps_s))) and cache.n_computed == 5
    # the interval given is the one used (it sets the row stride): the computed one gives the default's rows
    own = fv.nhc_rate_samples(imu, te[:3], te[1:4], 10.0)
    same = fv.nhc_rate_samples(imu, te[:3], te[1:4], 10.0, dt_imu_s=fv._imu_interval(imu.t_gps_s))
    assert all(_bits(x.tau_s, x.Q, x.G) == _bits(y.tau_s, y.Q, y.G) for x, y in zip(own, same))
    assert len(fv.nhc_rate_samples(imu, te[:1], te[1:2], 10.0, dt_imu_s=0.02)[0]) == 2 * len(own[0])
