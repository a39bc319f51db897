"""The batch solver's forward pass and smoother split over two processes (issue #4: the 1-h campaign on 2 cores).

The batch solver runs a forward fixed-lag pass (innovation test, slip-detector aiding, initial values) and then
Levenberg-Marquardt over the accepted rows (:func:`fgo_nav.estimators.graph.solve_graph`). The forward pass is
sequential (each epoch's test and aiding use the previous estimate) and the gtsam wheel holds the GIL, so a long
campaign is split in time at a junction epoch ``n_s`` (:func:`plan_split`: a moving epoch, ``JUNCTION_BALANCE``):

* the parent runs the forward pass of ``[0, n_s)`` as usual;
* a child (forked: :class:`ChildLink`; in this process when no fork is possible: :class:`InProcessLink`, the same
  result) starts a fresh forward pass (new builder, fixed-lag smoother, slip detector and constraint providers,
  the parent's navigation frame) a warm-up before the junction, runs to the end, and solves its half
  ``[n_s, n)`` by LM with the junction variables ``S`` free: the state of epoch ``n_s - 1``, the constants (base
  drift, inter-system and GLONASS biases) and the ambiguity arcs it uses at ``n_s - 1``. It eliminates its half
  onto ``S`` (:class:`HalfSolve`) and sends the marginal with its forward rows and reports (:class:`HalfSummary`);
* the parent adds that marginal as one linear container and ties its own arcs at ``n_s - 1`` exactly to the
  child's (the same single-difference ambiguity of the same raw phase), solves, and sends ``S`` back; the child
  moves its interior to the joint solution (one Gauss-Newton step of its half) and sends its epochs' rows.

Only small messages cross. The child's rows are its own forward pass's decisions, so the batch is not the
one-process batch: with the same rows it equals it to first order in how far the joint solution moves the
junction. The junction is checked before it is used (:func:`join_half`: the same plain keys at ``n_s - 1``, no
gross disagreement of the two forward passes there, every junction variable known to the parent); otherwise, or
when the child fails, the parent continues the forward pass through ``[n_s, n)`` itself: exactly the one-process
result (``stats["batch_split"]["used"]`` False, with the reason).
"""

from __future__ import annotations

import logging
import os
import pickle
import signal
import struct
import time
import weakref
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fgo_nav.estimators.graph import _key_dim
from fgo_nav.forked import read_exact

log = logging.getLogger(__name__)

#: first ambiguity key index of the child (the parent's arcs count from 0; a campaign has ~1e4 arcs)
CHILD_AMB_KEY0 = 10 ** 9
#: junction agreement of the two forward passes at epoch n_s - 1: antenna position [m], velocity [m/s], clock [m].
#: A gross-error check (the same trajectory, frame and clock in both): the halves are solved from their own data,
#: the forward values only start the child's LM (ucr float-rtk: a fresh float filter 60 s after its start was
#: 0.70 m from the parent's, its half solution within centimetres)
JUNCTION_MAX_POS_M = 5.0
JUNCTION_MAX_VEL_MPS = 1.0
JUNCTION_MAX_CLOCK_M = 30.0
#: the junction epoch is chosen where the vehicle moves (a stop shares keys across epochs): initial speed
#: above this [m/s] on the epochs within JUNCTION_CLEAR_S of it
JUNCTION_MIN_SPEED_MPS = 2.0
JUNCTION_CLEAR_S = 15.0
#: the parent's share of the campaign (plan_split): where both processes finish their first part together
JUNCTION_BALANCE = 0.62
#: the junction is searched within this fraction of the campaign around the balanced point
JUNCTION_SEARCH_FRACTION = 0.3
#: the junction's arc ties: the slip-free tie of section 4.4 (1e-8 cycle^2), GLONASS arcs in metres
JUNCTION_TIE_SIGMA_CYC = 1e-4
JUNCTION_TIE_SIGMA_M = 2e-5


@dataclass
class SplitPlan:
    """Where the forward pass is split: the parent runs ``[0, n_s)``, the child ``[lo_b, n)``."""

    n_s: int
    lo_b: int
    t_split_gps_s: float


@dataclass
class ChildSpec:
    """What the child's :func:`~fgo_nav.estimators.graph.solve_graph` call needs besides the campaign."""

    lo: int
    emit_from: int
    origin_ecef_m: np.ndarray


@dataclass
class HalfSummary:
    """What the child sends after solving its half (picklable): its rows, reports and the marginal of its half on
    the junction variables ``S`` (Schur complement, linearised at its half's solution)."""

    emit_from: int
    hi: int
    epoch_keys: list
    rows: dict                      # forward-pass rows [emit_from, hi): Solution column -> array
    half_rows: dict                 # the child's half solution (before the junction update), the same columns
    n_sats: np.ndarray
    has_gnss: np.ndarray
    rejected: dict
    fde_list: list
    fallback_epochs: list
    n_code_suspects: int
    stationary: dict                # t -> verdict of the child's stop detector, t >= the junction
    junction_keys: object           # EpochKeys of epoch emit_from - 1 in the child
    junction_state: tuple           # (antenna position ECEF [m], velocity, clock [s]) of that epoch
    junction_arcs: dict             # channel -> (key, metres) of the child's arcs used at epoch emit_from - 1
    s_keys: list                    # the junction variables, in the marginal's column order
    s_values: list                  # pack_values of the child's half solution at s_keys (linearisation point)
    marginal_a: np.ndarray          # whitened marginal |A dS - b|^2 on s_keys (dS: local coordinates)
    marginal_b: np.ndarray
    slip_payload: object = None
    cpu: dict = field(default_factory=dict)
    lm: dict = field(default_factory=dict)
    solver_fallbacks: int = 0


def plan_split(epochs, init, n_min: int, warmup_s: float) -> SplitPlan | None:
    """The junction of a split forward pass, or None (too short, no moving epoch near the balanced point).

    Args:
        epochs: the campaign's paired epochs.
        init: the initialiser's solution (its positions give the speed), or None.
        n_min: campaigns with fewer epochs are not split.
        warmup_s: the child starts this long before the junction [s].
    """
    n = len(epochs)
    if n < max(int(n_min), 4) or init is None or len(init.t_gps_s) < 2:
        return None
    t = np.array([e.t_gps_s for e in epochs], float)
    ti = np.asarray(init.t_gps_s, float)
    pi = np.asarray(init.pos_ecef_m, float)
    if not np.all(np.diff(ti) > 0):
        return None
    dt = np.diff(ti)
    sp = np.linalg.norm(np.diff(pi, axis=0), axis=1) / dt
    sp = np.where(np.isfinite(sp) & (dt <= 2.0), sp, 0.0)
    # speed at each epoch: the initialiser's velocity where it has one, else the slower of the two adjacent
    # position steps (NaN neighbours count as stopped)
    k = np.clip(np.searchsorted(ti, t), 1, len(ti) - 1)
    speed = np.minimum(sp[k - 1], sp[np.minimum(k, len(sp) - 1)])
    vel = getattr(init, "vel_enu_mps", None)
    if vel is not None and len(vel) == len(ti):
        j = np.clip(np.searchsorted(ti, t), 0, len(ti) - 1)
        v_sp = np.linalg.norm(np.asarray(vel, float)[j], axis=1)
        speed = np.where(np.isfinite(v_sp), v_sp, speed)
    moving = speed > JUNCTION_MIN_SPEED_MPS
    # the parent's forward pass ends when the child's forward pass, half LM and elimination end: the child's
    # epochs cost ~1.6x (1-h campaign: forward 6.7-6.9 ms an epoch in both, the child's LM + elimination 3.8 ms)
    t_bal = t[0] + JUNCTION_BALANCE * (t[-1] - t[0]) + (1.0 - JUNCTION_BALANCE) * warmup_s
    n_bal = int(np.searchsorted(t, t_bal))
    span = int(JUNCTION_SEARCH_FRACTION * n)
    cum = np.concatenate([[0], np.cumsum(~moving)])
    for off in range(span + 1):
        for cand in (n_bal + off, n_bal - off):
            if cand < 2 or cand >= n - 2:
                continue
            lo = int(np.searchsorted(t, t[cand] - JUNCTION_CLEAR_S))
            hi = int(np.searchsorted(t, t[cand] + JUNCTION_CLEAR_S, side="right"))
            if cum[hi] - cum[lo] == 0:
                lo_b = int(np.searchsorted(t, t[cand] - warmup_s))
                if lo_b < 1:
                    return None
                return SplitPlan(cand, lo_b, float(t[cand]))
    return None


class ChildLink:
    """A forked child with a pipe each way (length-prefixed pickles): the split's child answers twice.

    :meth:`start` returns None when no child can be made (no ``fork``, ``forked.ENABLED`` off, one CPU); the
    parent then runs the whole forward pass itself. A child that fails or dies reads as None at :meth:`recv`.
    """

    def __init__(self, pid: int, rfd: int, wfd: int):
        self.pid, self.rfd, self.wfd = pid, rfd, wfd
        self.child_cpu_s = 0.0
        self._st = {"rfd": rfd, "pid": pid, "child_cpu_s": 0.0}

    @classmethod
    def start(cls, fn, *args) -> "ChildLink | None":
        from fgo_nav import forked

        if not forked.ENABLED or not hasattr(os, "fork") or (os.cpu_count() or 1) < 2:
            return None
        try:
            p2c_r, p2c_w = os.pipe()
            c2p_r, c2p_w = os.pipe()
        except OSError:
            return None
        try:
            pid = os.fork()
        except OSError:
            for fd in (p2c_r, p2c_w, c2p_r, c2p_w):
                os.close(fd)
            return None
        if pid == 0:    # the child: never returns
            code = 1
            try:
                os.close(p2c_w)
                os.close(c2p_r)
                signal.signal(signal.SIGINT, signal.SIG_IGN)
                fn(_ChildEnd(p2c_r, c2p_w), *args)
                code = 0
            except BaseException:    # noqa: BLE001  (the parent carries on alone)
                code = 1
            finally:
                os._exit(code)
        os.close(p2c_r)
        os.close(c2p_w)
        link = cls(pid, c2p_r, p2c_w)
        weakref.finalize(link, _reap_link, link._st, p2c_w)
        return link

    def recv(self, timeout_s: float = 600.0):
        """The child's next message, or None (it failed, died or stayed silent for ``timeout_s``)."""
        try:
            head = read_exact(self.rfd, 8, timeout_s)
            if head is None:
                return None
            body = read_exact(self.rfd, struct.unpack("<Q", head)[0], timeout_s)
            return None if body is None else pickle.loads(body)
        except Exception as err:    # noqa: BLE001
            log.debug("split child: no message (%s)", err)
            return None

    def send(self, obj) -> bool:
        try:
            _write_msg(self.wfd, obj)
            return True
        except OSError:
            return False

    def close(self, kill: bool = False) -> None:
        _reap_link(self._st, self.wfd, kill)
        self.child_cpu_s = float(self._st.get("child_cpu_s", 0.0))


class _ChildEnd:
    def __init__(self, rfd: int, wfd: int):
        self.rfd, self.wfd = rfd, wfd

    def send(self, obj) -> None:
        _write_msg(self.wfd, obj)

    def recv(self):
        head = read_exact(self.rfd, 8, None)
        if head is None:
            return None
        body = read_exact(self.rfd, struct.unpack("<Q", head)[0], None)
        return None if body is None else pickle.loads(body)


def _write_msg(fd: int, obj) -> None:
    blob = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    view = memoryview(struct.pack("<Q", len(blob)) + blob)
    while view:
        view = view[os.write(fd, view):]


def _reap_link(st: dict, wfd: int, kill: bool = True) -> None:
    from fgo_nav.forked import reap_child

    try:
        os.close(wfd)
    except OSError:
        pass
    reap_child(st, kill)


class InProcessLink:
    """:class:`ChildLink`'s protocol run in this process (no fork, one CPU, or ``forked.ENABLED`` off): the child's
    work runs at the first :meth:`recv`, after the parent's forward pass; the same messages, the same result."""

    def __init__(self, solve, args: tuple, kwargs: dict, factory, spec: ChildSpec):
        self._job = (solve, args, kwargs, factory, spec)
        self._half = None
        self._reply = None
        self.child_cpu_s = 0.0

    def recv(self, timeout_s: float = 0.0):
        if self._half is None:
            solve, args, kwargs, factory, spec = self._job
            c0 = time.process_time()
            try:
                self._half = _run_half(solve, args, kwargs, factory, spec)
            except Exception as err:    # noqa: BLE001  (the parent carries on alone, as with a forked child)
                log.debug("split (in process): the child's half failed (%s)", err)
                return None
            finally:
                self.child_cpu_s += time.process_time() - c0
            return self._half.summary
        reply, self._reply = self._reply, None
        return reply

    def send(self, obj) -> bool:
        if self._half is None:
            return False
        c0 = time.process_time()
        try:
            self._reply = self._half.finish(unpack_values(obj))
        except Exception as err:    # noqa: BLE001
            log.debug("split (in process): the junction update failed (%s)", err)
            self._reply = None
        self.child_cpu_s += time.process_time() - c0
        return True

    def close(self, kill: bool = False) -> None:
        self._half = None


def start_child(solve, args: tuple, kwargs: dict, factory, spec: ChildSpec):
    """A forked :class:`ChildLink` when possible, else an :class:`InProcessLink` (the same result, sequential)."""
    return ChildLink.start(child_main, solve, args, kwargs, factory, spec) or InProcessLink(solve, args, kwargs,
                                                                                           factory, spec)


def _run_half(solve, args: tuple, kwargs: dict, factory, spec: ChildSpec):
    slip_source, providers = factory(spec.lo)
    try:
        return solve(*args, **dict(kwargs, slip_source=slip_source, providers=providers, _part=spec))
    finally:
        det = getattr(getattr(slip_source, "source", None), "__self__", None)
        if det is not None and hasattr(det, "close"):
            det.close()


def child_main(conn, solve, args: tuple, kwargs: dict, factory, spec: ChildSpec) -> None:
    """The forked child: the forward pass of ``[spec.lo, n)`` with fresh sources, its half solved, the summary
    sent; then, given the junction variables' final values, its epochs' rows."""
    # the child's warnings would repeat the parent's (same data); its outcome is in the summary
    logging.getLogger("fgo_nav").setLevel(logging.ERROR)
    half = _run_half(solve, args, kwargs, factory, spec)
    conn.send(half.summary)
    msg = conn.recv()
    if msg is not None:
        conn.send(half.finish(unpack_values(msg)))


class HalfSolve:
    """The child's half of the batch, kept in the child: its graph at its LM solution in an iSAM2 Bayes tree
    whose root holds the junction variables ``S`` (constrained last; QR, no relinearisation).

    The root gives the marginal of the half on ``S`` (its information matrix, and the Gauss-Newton step at the
    solution, ~0, for the right-hand side); after the parent's joint solve, priors pinning ``S`` at its final
    values re-eliminate the root only, and the back-substitution moves the interior to its conditional mean given
    ``S`` (one Gauss-Newton step of the half about its solution: the linearisation point stays the LM's).
    """

    #: sigma of the priors pinning S, relative to the tangent units (rad, m, m/s, s, cycles)
    PIN_SIGMA = 1e-7

    def __init__(self, graph, result, s_keys, sol_rows_fn, s_priors=None):
        from fgo_nav.estimators.solvers import _newest_last, isam2_params

        self.result, self.s_keys = result, list(s_keys)
        self.sol_rows_fn = sol_rows_fn
        self.isam = gtsam.ISAM2(isam2_params(qr=True, relinearize=False, wildfire=0.0))
        self.isam.update(graph, result, [], _newest_last(self.s_keys))
        order = self.s_keys
        info = np.asarray(self.isam.jointMarginalInformation(order).fullMatrix(), float)
        info = 0.5 * (info + info.T)
        delta = self.isam.getDelta()
        ds = np.concatenate([np.asarray(delta.at(k), float).reshape(-1) for k in order])
        # the marginal is (dS - ds)^T info (dS - ds) + const: as a quadratic dS^T info dS - 2 g^T dS, g = info ds
        g = info @ ds
        # the gauge priors the half put on its junction arcs (their parent arcs carry the parent's own priors and
        # the ties join them): taken out again, exactly (unary terms on S add to its marginal), so the joint
        # problem holds each arc's prior once
        col = 0
        for k in order:
            dk = _key_dim(k)
            if s_priors and k in s_priors:
                centre, sig = s_priors[k]
                w = 1.0 / float(sig) ** 2
                info[col, col] -= w
                g[col] -= w * (float(centre) - result.atDouble(k))
            col += dk
        # A^T A = info, A^T b = g, on the diagonally scaled matrix (clock columns in seconds); a direction the
        # half does not determine (e.g. the common mode of arcs that all continue at the junction) gets no row
        d = np.sqrt(np.clip(np.abs(np.diag(info)), 1e-300, None))
        scaled = info / np.outer(d, d)
        w, v = np.linalg.eigh(0.5 * (scaled + scaled.T))
        keep = w > 1e-12 * max(float(w.max()), 1e-300)
        rows = np.sqrt(w[keep])[:, None] * v[:, keep].T          # A in scaled coordinates
        self.marginal_a = (rows * d[None, :]).copy()
        self.marginal_b = (v[:, keep].T @ (g / d)) / np.sqrt(w[keep])
        self.summary = None

    def finish(self, s_final: gtsam.Values) -> dict:
        """The half's interior given the joint solution ``s_final`` of ``S``; returns the rows of its epochs."""
        c0 = time.process_time()
        pins = gtsam.NonlinearFactorGraph()
        for k in self.s_keys:
            ch = chr(gtsam.Symbol(k).chr())
            if ch == "X":
                pins.add(gtsam.PriorFactorPose3(k, s_final.atPose3(k), gtsam.noiseModel.Isotropic.Sigma(6, self.PIN_SIGMA)))
            elif ch == "B":
                pins.add(gtsam.PriorFactorConstantBias(k, s_final.atConstantBias(k),
                                                       gtsam.noiseModel.Isotropic.Sigma(6, self.PIN_SIGMA)))
            elif ch == "P":
                pins.add(gtsam.PriorFactorPoint3(k, s_final.atPoint3(k), gtsam.noiseModel.Isotropic.Sigma(3, self.PIN_SIGMA)))
            elif ch in "VA":
                pins.add(gtsam.PriorFactorVector(k, s_final.atVector(k), gtsam.noiseModel.Isotropic.Sigma(3, self.PIN_SIGMA)))
            else:
                # scalars: the clock in seconds needs a sigma in seconds (1e-7 m of range)
                sig = self.PIN_SIGMA / 299792458.0 if ch in "CDO" else self.PIN_SIGMA
                pins.add(gtsam.PriorFactorDouble(k, s_final.atDouble(k), gtsam.noiseModel.Isotropic.Sigma(1, sig)))
        self.isam.update(pins, gtsam.Values())
        final = self.isam.calculateEstimate()
        return {"rows": self.sol_rows_fn(final), "cpu_s": time.process_time() - c0}


def _local(a: gtsam.Values, b: gtsam.Values, k: int) -> np.ndarray:
    ch = chr(gtsam.Symbol(k).chr())
    if ch == "X":
        return np.asarray(a.atPose3(k).localCoordinates(b.atPose3(k)), float)
    if ch == "B":
        return np.asarray(a.atConstantBias(k).localCoordinates(b.atConstantBias(k)), float)
    if ch == "P":
        return np.asarray(b.atPoint3(k), float) - np.asarray(a.atPoint3(k), float)
    if ch in "VA":
        return np.asarray(b.atVector(k), float) - np.asarray(a.atVector(k), float)
    return np.array([b.atDouble(k) - a.atDouble(k)])


def junction_snapshot(builder, online, state, slip_source) -> dict:
    """The child's state right before its first emitted epoch (estimates of every arc and constant)."""
    est = {}
    t_prev = builder.prev_t
    arcs = {ch: (a.key, bool(a.metres)) for ch, a in builder.arcs.items() if t_prev is not None and a.last_t == t_prev}
    for arc in builder.arcs.values():
        if online.has(arc.key):
            est[arc.key] = (float(online.estimate(arc.key, "double")), bool(arc.metres))
    for k in builder.constant_keys:
        if online.has(k):
            try:
                est[k] = (float(online.estimate(k, "double")), None)
            except RuntimeError:
                pass
    snap = getattr(slip_source, "snapshot", None)
    pk = builder.prev_keys
    state_vals = None
    if pk is not None:
        ks = [k for k in (pk.x, pk.v, pk.b if pk.pose else pk.a, pk.c, pk.d) if k is not None]
        if online.has_all(ks):
            state_vals = online.estimates(ks)
    return {"keys": builder.prev_keys, "state_values": state_vals, "state": None if state is None else
            (np.asarray(state.pos_ecef_m, float).copy(), np.asarray(state.vel, float).copy(), float(state.clock_s)),
            "estimates": est, "slip": snap() if snap is not None else None,
            "n_code_suspects": int(builder.n_code_suspects), "arcs": arcs}


def carried_variables(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, snap: dict,
                      amb_sigma_cyc: float) -> dict:
    """Variables the emitted rows touch that the child made before the junction: key -> (value, sigma).

    Ambiguities get the new-arc prior sigma (cycles, or metres for GLONASS arcs at 0.25 m a cycle, more than
    any GLONASS wavelength); other variables (states of epoch ``n_s - 1``, constants) get ``None``: the
    parent's variables of the same key take their place.
    """
    out = {}
    est = snap["estimates"]
    for k in graph.keyVector():
        if values.exists(k) or k in out:
            continue
        if k in est and est[k][1] is not None:
            metres = est[k][1]
            out[k] = (est[k][0], amb_sigma_cyc * (0.25 if metres else 1.0))
        else:
            out[k] = (est[k][0] if k in est else None, None)
    return out


def join_half(part: HalfSummary, *, epochs, sol, full_graph, full_values, epoch_keys, n_sats, has_gnss, rejected,
              fde_list, builder, slip_source, info: dict) -> str | None:
    """Join the child's half into the parent's batch before its LM: the child's marginal on the junction
    variables as one linear container, the arcs both halves use at epoch ``n_s - 1`` tied exactly, the child's
    forward rows and reports merged. Returns why it cannot be joined (nothing changed then), or None.
    """
    n_s = part.emit_from
    if not epoch_keys or epoch_keys[-1].index != n_s - 1:
        return "the parent has no state at the epoch before the junction"
    a_keys, b_keys = epoch_keys[-1], part.junction_keys
    if b_keys is None or part.junction_state is None:
        return "the child has no state at the epoch before the junction"
    for name in ("x", "v", "c", "d", "b", "a"):
        if getattr(a_keys, name) != getattr(b_keys, name):
            return f"the halves' keys differ at the junction ({name})"
    if gtsam.Symbol(a_keys.x).index() != n_s - 1:
        return "the epoch before the junction shares a stop state"
    if not part.epoch_keys or part.epoch_keys[0].index != n_s or gtsam.Symbol(part.epoch_keys[0].x).index() != n_s:
        return "the junction epoch has no state of its own in the child"
    pos_b, vel_b, clk_b = part.junction_state
    dpos = float(np.linalg.norm(np.asarray(sol.pos_ecef_m[n_s - 1], float) - pos_b))
    dvel = float(np.linalg.norm(np.asarray(full_values.atVector(a_keys.v), float) - vel_b))
    dclk = abs(float(full_values.atDouble(a_keys.c)) - clk_b) * 299792458.0
    if not (dpos <= JUNCTION_MAX_POS_M and dvel <= JUNCTION_MAX_VEL_MPS and dclk <= JUNCTION_MAX_CLOCK_M):
        return (f"the halves disagree at the junction (position {dpos:.3f} m, velocity {dvel:.3f} m/s, clock "
                f"{dclk:.2f} m)")
    s_vals = unpack_values(part.s_values)
    child_amb = {kb for kb, _ in part.junction_arcs.values()}
    new_vals = gtsam.Values()
    for k in part.s_keys:
        if full_values.exists(k):
            continue
        if k not in child_amb:
            return f"the child's junction variable {gtsam.DefaultKeyFormatter(k)} is not in the parent"
        new_vals.insert(k, s_vals.atDouble(k))
    if not np.all(np.isfinite(part.marginal_a)) or not np.all(np.isfinite(part.marginal_b)):
        return "the child's marginal is not finite"
    # the marginal: one container over S at the child's solution (local coordinates there)
    terms, col = [], 0
    for k in part.s_keys:
        d = _key_dim(k)
        terms.append((k, part.marginal_a[:, col:col + d]))
        col += d
    if col != part.marginal_a.shape[1]:
        return "the child's marginal does not match its variables"
    m = part.marginal_b.shape[0]
    cond = gtsam.GaussianConditional(terms, 1, part.marginal_b, gtsam.noiseModel.Unit.Create(m))
    gg = gtsam.GaussianFactorGraph()
    gg.push_back(cond)
    extra = gtsam.NonlinearFactorGraph()
    extra.add(gtsam.LinearContainerFactor(gtsam.JacobianFactor(gg), s_vals))
    # an arc both halves used at epoch n_s - 1 is the same single-difference ambiguity of the same raw phase in
    # both (the builders difference the raw phases; slips are ties between variables): tied exactly
    t_prev = float(epochs[n_s - 1].t_gps_s)
    n_tied = 0
    for ch, (kb, metres) in part.junction_arcs.items():
        arc = builder.arcs.get(ch)
        if arc is None or arc.last_t != t_prev or bool(arc.metres) != metres or kb not in part.s_keys:
            continue
        extra.add(gtsam.BetweenFactorDouble(arc.key, kb, 0.0, gtsam.noiseModel.Isotropic.Sigma(
            1, JUNCTION_TIE_SIGMA_M if metres else JUNCTION_TIE_SIGMA_CYC)))
        n_tied += 1
    # --- join (nothing above changed the parent)
    full_graph.push_back(extra)
    full_values.insert(new_vals)
    sl = slice(n_s, part.hi)
    for name, arr in part.rows.items():
        getattr(sol, name)[sl] = arr
    n_sats[sl] = part.n_sats
    has_gnss[sl] = part.has_gnss
    for k, v in part.rejected.items():
        rejected[k] = rejected.get(k, 0) + int(v)
    fde_list.extend(part.fde_list)
    builder.fallback_epochs.update(part.fallback_epochs)
    builder.n_code_suspects += int(part.n_code_suspects)
    for prov in builder.providers:
        if hasattr(prov, "stationary") and part.stationary:
            prov.stationary.update(part.stationary)
    absorb = getattr(slip_source, "absorb", None)
    if absorb is not None and part.slip_payload is not None:
        absorb(part.slip_payload)
    info["solver_fallbacks"] = int(part.solver_fallbacks)
    info["tied_arcs"] = n_tied
    return None


def finish_join(link, part: HalfSummary, result: gtsam.Values, sol) -> float | None:
    """After the parent's LM: the junction variables' final values to the child, its epochs' rows back into
    ``sol``. Returns the child's CPU time of that update [s], or None (the child did not answer: its own half
    solution is written instead, with a warning)."""
    s_final = gtsam.Values()
    for k in part.s_keys:
        s_final.insert(k, _value_of(result, k))
    try:
        lin = unpack_values(part.s_values)
        k = part.junction_keys.x
        a = lin.atPose3(k).translation() if part.junction_keys.pose else lin.atPoint3(k)
        b = result.atPose3(k).translation() if part.junction_keys.pose else result.atPoint3(k)
        info_shift = float(np.linalg.norm(np.asarray(a, float) - np.asarray(b, float)))
    except Exception:    # noqa: BLE001  (a report only)
        info_shift = float("nan")
    part.lm["junction_shift_m"] = info_shift
    rows = None
    if link.send(pack_values(s_final)):
        rows = link.recv(300.0)
    ok = isinstance(rows, dict) and isinstance(rows.get("rows"), dict)
    sl = slice(part.emit_from, part.hi)
    for name, arr in (rows["rows"] if ok else part.half_rows).items():
        getattr(sol, name)[sl] = arr
    return float(rows["cpu_s"]) if ok else None


def _value_of(values: gtsam.Values, k: int):
    ch = chr(gtsam.Symbol(k).chr())
    if ch == "X":
        return values.atPose3(k)
    if ch == "P":
        return values.atPoint3(k)
    if ch in "VA":
        return values.atVector(k)
    if ch == "B":
        return values.atConstantBias(k)
    return values.atDouble(k)


def slip_delta(now: dict, then: dict) -> dict:
    """``now - then`` of a detector's stats dict (counters, per-satellite counter dicts, appended lists)."""
    out = {}
    for k, v in now.items():
        old = then.get(k)
        if isinstance(v, bool):
            continue
        if isinstance(v, (int, float)):
            out[k] = v - (old or 0)
        elif isinstance(v, dict):
            old = old or {}
            out[k] = {kk: vv - old.get(kk, 0) for kk, vv in v.items()
                      if isinstance(vv, (int, float)) and vv - old.get(kk, 0) != 0}
        elif isinstance(v, list):
            out[k] = list(v[len(old or []):])
    return out


def slip_add(stats: dict, delta: dict) -> None:
    """Add :func:`slip_delta`'s output into a detector's stats dict."""
    for k, v in delta.items():
        if isinstance(v, (int, float)):
            stats[k] = stats.get(k, 0) + v
        elif isinstance(v, dict):
            d = stats.setdefault(k, {})
            for kk, vv in v.items():
                d[kk] = d.get(kk, 0) + vv
        elif isinstance(v, list):
            stats.setdefault(k, []).extend(v)



def pack_values(values: gtsam.Values) -> list:
    """``Values`` as a picklable list of (key, value) (the wheel's ``Values`` does not pickle with poses)."""
    return [(k, _value_of(values, k)) for k in values.keys()]


def unpack_values(items: list) -> gtsam.Values:
    out = gtsam.Values()
    for k, v in items:
        out.insert(k, v)
    return out
