"""Offline refinement: a batch least-squares smoother over a whole trajectory and its map.

The problem is given as plain arrays (`SmootherProblem`): pose nodes ``(x, y, theta)`` at chosen
times, the odometry between consecutive nodes as SE(2) increments in the frame of the earlier
node (pre-integrated, with covariances), a prior on the first node (the anchor of the map
frame), and range-bearing readings, each taken at one node of one landmark. `refine` minimises

    ||p_0 - prior||^2_P0 + sum_i ||between(p_i, p_i+1) - u_i||^2_U_i
        + sum_k rho(||h(p_k, l_k) - z_k||^2_R_k)

by Levenberg-Marquardt on the sparse normal equations (analytic sparse Jacobian, one sparse
LU per iteration: `scipy.sparse.linalg.splu`), started from the given estimate (e.g. the
filter's). Why not `scipy.optimize.least_squares`: with a sparse Jacobian it only offers the
iterative LSMR trust-region solver, and on these long pose chains (condition number growing
with the chain's length squared) it did not converge - measured on MRCLAM robot 1 (1012
nodes): 50 evaluations in 0.5 s left the cost at 348 against an optimum of 46; with tight
LSMR tolerances 170 s. The direct solve converges in 8-9 iterations, about a second.

Every residual is whitened by the Cholesky factor of its covariance, so it is in units of its
standard deviation. The robust loss is Huber on each reading's whitened 2-vector norm with
scale ``ROBUST_SCALE = 3`` (sigma), applied by iteratively re-weighted least squares: a Gaussian
reading is inside 3 sigma 99 % of the time (chi with 2 dof), so inliers keep their squared cost
and an outlier's pull grows only linearly - a reason that holds for any recording whose noise
is modelled honestly. The prior and the odometry are not robustified (no outliers of that
kind: they are the motion model itself).

Marginal covariances come from the Gauss-Newton information ``J^T W J`` at the solution (W:
the robust weights): the diagonal blocks of its inverse for every pose node (3x3) and landmark
(2x2), exactly, in O(m L^2) (`marginals`: the pose block is block tridiagonal; the landmarks
are eliminated by Woodbury's identity).

    from slam.refine import SmootherProblem, increments_from_controls, refine
    u, U = increments_from_controls(BicycleModel(0.14), controls, control_covs, dts)
    result = refine(SmootherProblem(poses, u, U, prior_cov,
                                    obs_node, obs_landmark, obs_z, obs_cov, landmarks))
    result.poses, result.landmarks, result.pose_covs, result.landmark_covs
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.linalg import splu

from slam.geometry import wrap_angle
from slam.motion import MotionModel

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int_]
log = logging.getLogger(__name__)

#: Huber scale of the robust loss, in standard deviations of the whitened residuals.
ROBUST_SCALE = 3.0
#: Stop when an iteration lowers the cost by less than this fraction.
COST_TOLERANCE = 1e-9
#: At most this many Gauss-Newton (Jacobian) iterations per solve.
MAX_ITERATIONS = 50
#: Levenberg-Marquardt damping of the first iteration (relative to the information diagonal).
LM_INITIAL_DAMPING = 1e-4
#: Added to an increment covariance made from a motion model's control noise: (1 mm)^2,
#: (1 mm)^2, (1 mrad)^2. One held control moves the pose on a curve, so its covariance has
#: rank 2; wheels slip sideways by about that much per step, and it keeps the whitening defined.
INCREMENT_FLOOR = np.diag([1e-6, 1e-6, 1e-6])


@dataclass(frozen=True)
class SmootherProblem:
    """A smoothing problem on plain arrays (m nodes, L landmarks, K readings).

    ``poses`` (m, 3): the initial estimate of the nodes (the first node's prior mean is
    ``prior_pose``, default ``poses[0]``); ``increments`` (m-1, 3) and ``increment_covs``
    (m-1, 3, 3): odometry from node i to i+1 in node i's frame; ``prior_cov`` (3, 3): the
    prior of node 0. Readings: ``obs_node`` (K,) node index, ``obs_landmark`` (K,) landmark
    index into ``landmarks`` (L, 2) (the initial map), ``obs_z`` (K, 2) (range, bearing),
    ``obs_cov`` (K, 2, 2), ``sensor_offset`` (2,) or (K, 2) in the robot frame.
    """

    poses: FloatArray
    increments: FloatArray
    increment_covs: FloatArray
    prior_cov: FloatArray
    obs_node: IntArray
    obs_landmark: IntArray
    obs_z: FloatArray
    obs_cov: FloatArray
    landmarks: FloatArray
    sensor_offset: FloatArray | tuple[float, float] = (0.0, 0.0)
    prior_pose: FloatArray | None = None

    @property
    def n_nodes(self) -> int:
        """Number of pose nodes m."""
        return int(np.asarray(self.poses).shape[0])

    @property
    def n_landmarks(self) -> int:
        """Number of landmarks L."""
        return int(np.asarray(self.landmarks).reshape(-1, 2).shape[0])


@dataclass(frozen=True)
class SmootherResult:
    """The refined poses (m, 3) and landmarks (L, 2), their marginal covariances, and how the
    solve went (``cost`` = half the sum of squared robust whitened residuals)."""

    poses: FloatArray
    landmarks: FloatArray
    pose_covs: FloatArray
    landmark_covs: FloatArray
    cost: float
    initial_cost: float
    iterations: int
    success: bool
    seconds: float
    # the Gauss-Newton information J^T W J at the solution (poses, then landmarks): for joint
    # covariances beyond the marginals (e.g. of the last pose and the map, `joint_covariance`)
    information: sp.csc_matrix | None = None


def joint_covariance(information: sp.spmatrix, index: IntArray) -> FloatArray:
    """The joint covariance of the variables ``index`` (into poses then landmarks, as the
    information is laid out): those columns of its inverse, by one sparse LU."""
    idx = np.asarray(index, dtype=np.int_).reshape(-1)
    n = information.shape[0]
    unit = np.zeros((n, idx.size))
    unit[idx, np.arange(idx.size)] = 1.0
    cols = splu(sp.csc_matrix(information)).solve(unit)
    block = cols[idx]
    return 0.5 * (block + block.T)


def increments_from_controls(
    model: MotionModel,
    controls: FloatArray,
    control_covs: FloatArray,
    dts: FloatArray,
    floor: FloatArray = INCREMENT_FLOOR,
) -> tuple[FloatArray, FloatArray]:
    """Odometry increments (n, 3) and covariances (n, 3, 3) of one prediction per step.

    Step i moves the pose by ``model.step`` under ``controls[i]`` (covariance
    ``control_covs[i]``) over ``dts[i]``; the increment is that motion in the frame of the
    pose before it (the step from the origin), its covariance ``F_u U F_u^T + floor``. For a
    recorded run: the controls the filter predicted with between two kept poses.
    """
    k = model.control_dim
    u = np.asarray(controls, dtype=float).reshape(-1, k)
    U = np.asarray(control_covs, dtype=float).reshape(-1, k, k)
    dt = np.asarray(dts, dtype=float).reshape(-1)
    if not (u.shape[0] == U.shape[0] == dt.shape[0]):
        raise ValueError("controls, control_covs and dts must have the same length")
    inc = np.empty((u.shape[0], 3))
    cov = np.empty((u.shape[0], 3, 3))
    origin = np.zeros(3)
    for i in range(u.shape[0]):
        inc[i], _, F_u = model.step(origin, u[i], float(dt[i]))
        cov[i] = F_u @ U[i] @ F_u.T + floor
    return inc, cov


def _whitener(covs: FloatArray, what: str) -> FloatArray:
    """``W`` (n, d, d) with ``W^T W = cov^-1`` (inverse of the lower Cholesky factor)."""
    try:
        L = np.linalg.cholesky(covs)
    except np.linalg.LinAlgError:
        raise ValueError(f"every {what} covariance must be positive definite") from None
    eye = np.broadcast_to(np.eye(covs.shape[-1]), covs.shape)
    return np.linalg.solve(L, eye)


@dataclass(frozen=True)
class _Layout:
    """Checked arrays of a problem and the whiteners of its residual blocks."""

    m: int
    n_lm: int
    u: FloatArray
    W_u: FloatArray
    W_0: FloatArray
    prior: FloatArray
    node: IntArray
    lm: IntArray
    z: FloatArray
    W_z: FloatArray
    off: FloatArray

    @property
    def n_vars(self) -> int:
        return 3 * self.m + 2 * self.n_lm


def _layout(pb: SmootherProblem) -> _Layout:
    poses = np.asarray(pb.poses, dtype=float).reshape(-1, 3)
    m = poses.shape[0]
    lms = np.asarray(pb.landmarks, dtype=float).reshape(-1, 2)
    u = np.asarray(pb.increments, dtype=float).reshape(-1, 3)
    U = np.asarray(pb.increment_covs, dtype=float).reshape(-1, 3, 3)
    node = np.asarray(pb.obs_node, dtype=np.int_).reshape(-1)
    lm = np.asarray(pb.obs_landmark, dtype=np.int_).reshape(-1)
    z = np.asarray(pb.obs_z, dtype=float).reshape(-1, 2)
    R = np.asarray(pb.obs_cov, dtype=float).reshape(-1, 2, 2)
    k = node.size
    if m < 1 or u.shape[0] != m - 1 or U.shape[0] != m - 1:
        raise ValueError(f"{m} nodes need {m - 1} increments and covariances, got {u.shape[0]}")
    if not (lm.size == k and z.shape[0] == k and R.shape[0] == k):
        raise ValueError("obs_node, obs_landmark, obs_z and obs_cov must have the same length")
    if k and (node.min() < 0 or node.max() >= m or lm.min() < 0 or lm.max() >= lms.shape[0]):
        raise ValueError("a reading names a node or landmark index out of range")
    arrays = (poses, lms, u, U, z, R)
    if not all(np.isfinite(a).all() for a in arrays):
        raise ValueError("the problem holds a non-finite value")
    prior = poses[0] if pb.prior_pose is None else np.asarray(pb.prior_pose, dtype=float)
    off = np.array(np.broadcast_to(np.asarray(pb.sensor_offset, dtype=float), (k, 2)))
    W_0 = _whitener(np.asarray(pb.prior_cov, dtype=float).reshape(1, 3, 3), "prior")[0]
    return _Layout(
        m=m,
        n_lm=lms.shape[0],
        u=u,
        W_u=_whitener(U, "increment") if m > 1 else np.zeros((0, 3, 3)),
        W_0=W_0,
        prior=prior.reshape(3),
        node=node,
        lm=lm,
        z=z,
        W_z=_whitener(R, "reading") if k else np.zeros((0, 2, 2)),
        off=off,
    )


def _odometry_terms(p: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``between(p_i, p_i+1) - u_i`` (m-1, 3) and its Jacobians (m-1, 3, 3) wrt both poses."""
    a, b = p[:-1], p[1:]
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    e = np.empty_like(u)
    e[:, 0] = c * dx + s * dy - u[:, 0]
    e[:, 1] = -s * dx + c * dy - u[:, 1]
    e[:, 2] = wrap_angle(b[:, 2] - a[:, 2] - u[:, 2])
    Ja = np.zeros((u.shape[0], 3, 3))
    Ja[:, 0, 0], Ja[:, 0, 1], Ja[:, 0, 2] = -c, -s, -s * dx + c * dy
    Ja[:, 1, 0], Ja[:, 1, 1], Ja[:, 1, 2] = s, -c, -c * dx - s * dy
    Ja[:, 2, 2] = -1.0
    Jb = np.zeros_like(Ja)
    Jb[:, 0, 0], Jb[:, 0, 1], Jb[:, 1, 0], Jb[:, 1, 1] = c, s, -s, c
    Jb[:, 2, 2] = 1.0
    return e, Ja, Jb


def _reading_terms(
    p: FloatArray, lms: FloatArray, ly: _Layout
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``h(p_k, l_k) - z_k`` (K, 2) and its Jacobians wrt the pose (K, 2, 3) and landmark."""
    q = p[ly.node]
    c, s = np.cos(q[:, 2]), np.sin(q[:, 2])
    f, left = ly.off[:, 0], ly.off[:, 1]
    lm = lms[ly.lm]
    dx = lm[:, 0] - (q[:, 0] + c * f - s * left)
    dy = lm[:, 1] - (q[:, 1] + s * f + c * left)
    dsx, dsy = -s * f - c * left, c * f - s * left
    r2 = dx * dx + dy * dy
    r = np.sqrt(r2)
    if np.any(~(r > 1e-9)):
        raise ValueError("a landmark coincides with the sensor: its bearing is undefined")
    e = np.empty_like(ly.z)
    e[:, 0] = r - ly.z[:, 0]
    e[:, 1] = wrap_angle(np.arctan2(dy, dx) - q[:, 2] - ly.z[:, 1])
    Jl = np.empty((r.size, 2, 2))
    Jl[:, 0, 0], Jl[:, 0, 1] = dx / r, dy / r
    Jl[:, 1, 0], Jl[:, 1, 1] = -dy / r2, dx / r2
    Jp = np.empty((r.size, 2, 3))
    Jp[:, :, :2] = -Jl
    Jp[:, :, 2] = -(Jl[:, :, 0] * dsx[:, None] + Jl[:, :, 1] * dsy[:, None])
    Jp[:, 1, 2] -= 1.0
    return e, Jp, Jl


def _residuals(x: FloatArray, ly: _Layout) -> FloatArray:
    p = x[: 3 * ly.m].reshape(-1, 3)
    lms = x[3 * ly.m :].reshape(-1, 2)
    e0 = p[0] - ly.prior
    e0[2] = wrap_angle(e0[2])
    parts = [ly.W_0 @ e0]
    if ly.m > 1:
        e, _, _ = _odometry_terms(p, ly.u)
        parts.append(np.einsum("kij,kj->ki", ly.W_u, e).reshape(-1))
    if ly.node.size:
        ez, _, _ = _reading_terms(p, lms, ly)
        parts.append(np.einsum("kij,kj->ki", ly.W_z, ez).reshape(-1))
    return np.concatenate(parts)


def _blocks(rows0: int, cols: IntArray, J: FloatArray) -> tuple[FloatArray, ...]:
    """COO (row, col, value) of dense blocks J (n, a, b) at rows ``rows0 + a i``, cols[i]+..b."""
    n, a, b = J.shape
    r = rows0 + a * np.arange(n)[:, None, None] + np.arange(a)[None, :, None]
    c = cols[:, None, None] + np.arange(b)[None, None, :]
    return (
        np.broadcast_to(r, J.shape).reshape(-1),
        np.broadcast_to(c, J.shape).reshape(-1),
        J.reshape(-1),
    )


def _jacobian(x: FloatArray, ly: _Layout) -> sp.csr_matrix:
    p = x[: 3 * ly.m].reshape(-1, 3)
    lms = x[3 * ly.m :].reshape(-1, 2)
    parts = [_blocks(0, np.array([0]), ly.W_0[None])]
    row = 3
    if ly.m > 1:
        _, Ja, Jb = _odometry_terms(p, ly.u)
        i = np.arange(ly.m - 1)
        parts.append(_blocks(row, 3 * i, ly.W_u @ Ja))
        parts.append(_blocks(row, 3 * (i + 1), ly.W_u @ Jb))
        row += 3 * (ly.m - 1)
    if ly.node.size:
        _, Jp, Jl = _reading_terms(p, lms, ly)
        parts.append(_blocks(row, 3 * ly.node, ly.W_z @ Jp))
        parts.append(_blocks(row, 3 * ly.m + 2 * ly.lm, ly.W_z @ Jl))
        row += 2 * ly.node.size
    r, c, v = (np.concatenate(a) for a in zip(*parts, strict=True))
    return sp.csr_matrix((v, (r, c)), shape=(row, ly.n_vars))


def _information(J: sp.csr_matrix, w: FloatArray) -> sp.csc_matrix:
    """``J^T diag(w) J`` (the Gauss-Newton information with robust weights ``w``)."""
    info: sp.csc_matrix = (J.T @ sp.diags(w) @ J).tocsc()
    return info


def _tridiagonal_blocks(A: sp.csc_matrix, m: int) -> tuple[FloatArray, FloatArray]:
    """Diagonal (m, 3, 3) and super-diagonal (m-1, 3, 3) blocks of a block-tridiagonal A."""
    coo = A.tocoo()
    bi, bj = coo.row // 3, coo.col // 3
    D = np.zeros((m, 3, 3))
    E = np.zeros((max(m - 1, 0), 3, 3))
    on = bi == bj
    np.add.at(D, (bi[on], coo.row[on] % 3, coo.col[on] % 3), coo.data[on])
    up = bj == bi + 1
    np.add.at(E, (bi[up], coo.row[up] % 3, coo.col[up] % 3), coo.data[up])
    if np.any(np.abs(bj - bi) > 1):
        raise ValueError("the pose information is not block tridiagonal")
    return D, E


def _tridiagonal_inverse_blocks(D: FloatArray, E: FloatArray) -> FloatArray:
    """Diagonal blocks of the inverse of a block-tridiagonal SPD matrix (block LDL^T, then
    the backward recursion ``X_i = S_i^-1 + S_i^-1 E_i X_i+1 E_i^T S_i^-1``), O(m)."""
    m = D.shape[0]
    Sinv = np.empty_like(D)
    S = D[0]
    for i in range(m):
        if i:
            S = D[i] - E[i - 1].T @ Sinv[i - 1] @ E[i - 1]
        Sinv[i] = np.linalg.inv(S)
    X = np.empty_like(D)
    X[-1] = Sinv[-1]
    for i in range(m - 2, -1, -1):
        G = Sinv[i] @ E[i]
        X[i] = Sinv[i] + G @ X[i + 1] @ G.T
    return X


def marginals(info: sp.spmatrix, m: int) -> tuple[FloatArray, FloatArray]:
    """Marginal covariances of the m poses (m, 3, 3) and the landmarks (L, 2, 2) from the
    information matrix (poses first, in chain order, then landmarks).

    The pose block A is block tridiagonal (prior, odometry chain, readings on the diagonal);
    with the landmark block C and the coupling B, ``Sigma_pp = A^-1 + Y S^-1 Y^T`` with
    ``Y = A^-1 B`` and the landmarks' marginal ``S^-1``, ``S = C - B^T Y`` (Woodbury). Exact,
    and O(m L^2) instead of O(m^2).
    """
    info = sp.csc_matrix(info)
    n3 = 3 * m
    A = info[:n3, :n3]
    X = _tridiagonal_inverse_blocks(*_tridiagonal_blocks(A, m))
    if info.shape[0] == n3:
        return X, np.zeros((0, 2, 2))
    B = info[:n3, n3:].toarray()
    C = info[n3:, n3:].toarray()
    Y = splu(A.tocsc()).solve(B)
    S_inv = np.linalg.inv(C - B.T @ Y)
    S_inv = 0.5 * (S_inv + S_inv.T)
    Yb = Y.reshape(m, 3, -1)
    pose = X + Yb @ S_inv[None] @ Yb.transpose(0, 2, 1)
    k = S_inv.shape[0] // 2
    idx = np.arange(k)
    lm = S_inv.reshape(k, 2, k, 2)[idx, :, idx, :]
    return 0.5 * (pose + pose.transpose(0, 2, 1)), lm


def _robust_weights(r: FloatArray, ly: _Layout, scale: float) -> FloatArray:
    """IRLS weights per residual: Huber on the norm of each whitened reading (2-vector)."""
    w = np.ones_like(r)
    k = ly.node.size
    if k and math.isfinite(scale):
        start = 3 * ly.m
        norm = np.linalg.norm(r[start:].reshape(k, 2), axis=1)
        wk = np.where(norm > scale, scale / np.maximum(norm, 1e-300), 1.0)
        w[start:] = np.repeat(wk, 2)
    return w


def _robust_cost(r: FloatArray, ly: _Layout, scale: float) -> float:
    """Half the Huber cost: squares for the prior, odometry and inlying readings."""
    start = 3 * ly.m
    cost = float(r[:start] @ r[:start])
    k = ly.node.size
    if k:
        norm = np.linalg.norm(r[start:].reshape(k, 2), axis=1)
        if math.isfinite(scale):
            big = norm > scale
            cost += float(np.sum(norm[~big] ** 2) + np.sum(2.0 * scale * norm[big] - scale**2))
        else:
            cost += float(norm @ norm)
    return 0.5 * cost


@dataclass(frozen=True)
class _Solve:
    x: FloatArray
    cost: float
    initial_cost: float
    iterations: int
    converged: bool
    info: sp.csc_matrix


def _levenberg_marquardt(x0: FloatArray, ly: _Layout, scale: float) -> _Solve:
    """Robust (IRLS) Levenberg-Marquardt with sparse direct solves of the normal equations."""
    x = x0.copy()
    r = _residuals(x, ly)
    cost = initial = _robust_cost(r, ly, scale)
    lam = LM_INITIAL_DAMPING
    converged = False
    iterations = 0
    while iterations < MAX_ITERATIONS:
        iterations += 1
        J = _jacobian(x, ly)
        w = _robust_weights(r, ly, scale)
        H = _information(J, w)
        g = J.T @ (w * r)
        d = H.diagonal()
        while True:
            step = splu((H + sp.diags(lam * d)).tocsc()).solve(-g)
            x_new = x + step
            r_new = _residuals(x_new, ly)
            cost_new = _robust_cost(r_new, ly, scale)
            if cost_new <= cost or lam > 1e12:
                break
            lam *= 10.0
        if cost_new > cost:  # not even a tiny step lowers the cost: a minimum to rounding
            converged = True
            break
        done = cost - cost_new <= COST_TOLERANCE * cost
        x, r, cost = x_new, r_new, cost_new
        lam = max(lam / 10.0, 1e-12)
        if done:
            converged = True
            break
    J = _jacobian(x, ly)
    info = _information(J, _robust_weights(r, ly, scale))
    return _Solve(x, cost, initial, iterations, converged, info)


def refine(problem: SmootherProblem, robust_scale: float = ROBUST_SCALE) -> SmootherResult:
    """Solve the smoothing problem from its initial estimate; marginal covariances included.

    ``robust_scale``: the Huber scale in sigmas (``math.inf``: plain least squares).
    ValueError on a malformed problem (the message says what).
    """
    started = time.perf_counter()
    ly = _layout(problem)
    x0 = np.concatenate(
        [
            np.asarray(problem.poses, dtype=float).reshape(-1),
            np.asarray(problem.landmarks, dtype=float).reshape(-1),
        ]
    )
    sol = _levenberg_marquardt(x0, ly, robust_scale)
    poses = sol.x[: 3 * ly.m].reshape(-1, 3).copy()
    poses[:, 2] = wrap_angle(poses[:, 2])
    pose_covs, lm_covs = marginals(sol.info, ly.m)
    log.debug(
        "refine: cost %.1f -> %.1f in %d iterations", sol.initial_cost, sol.cost, sol.iterations
    )
    return SmootherResult(
        poses=poses,
        landmarks=sol.x[3 * ly.m :].reshape(-1, 2).copy(),
        pose_covs=pose_covs,
        landmark_covs=lm_covs,
        cost=sol.cost,
        initial_cost=sol.initial_cost,
        iterations=sol.iterations,
        success=sol.converged,
        seconds=time.perf_counter() - started,
        information=sol.info,
    )
