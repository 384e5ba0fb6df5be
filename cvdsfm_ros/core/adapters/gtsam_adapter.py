"""Everything the package needs from GTSAM, in one module (gtsam 4.3 Python wheel).

GTSAM's Pose3 tangent order is [rotation, translation] in the body frame; ROS covariances are
(x, y, z, rx, ry, rz) in the parent frame. :func:`pose_cov_to_ros` converts between them.
"""

from __future__ import annotations

import logging
import re
from typing import Dict, Iterable, List, Optional, Sequence

import gtsam
import numpy as np

LOG = logging.getLogger(__name__)

#: exceptions GTSAM raises on degenerate systems (IndeterminantLinearSystemException,
#: CheiralityException both arrive as RuntimeError subclasses in the wheel)
# IndexError: a key missing from the Bayes tree (e.g. marginals of a variable just removed).
GTSAM_ERRORS = (RuntimeError, ValueError, IndexError)


def pose_key(slot: int) -> int:
    """Key of the pose variable of a slot."""
    return gtsam.symbol('x', slot)


def landmark_key(lm: int) -> int:
    """Key of a landmark variable."""
    return gtsam.symbol('l', lm)


_POSE_CHR, _LANDMARK_CHR = ord('x'), ord('l')  # the symbols' characters (the keys' top byte)


def is_pose_key(key: int) -> bool:
    """Whether a key is a pose (symbol 'x': GTSAM keeps a symbol's character in the top byte)."""
    return (int(key) >> 56) == _POSE_CHR


def pose_key_mask(keys: np.ndarray) -> np.ndarray:
    """:func:`is_pose_key` of each key of a uint64 array (a boolean array)."""
    return (np.asarray(keys, dtype=np.uint64) >> np.uint64(56)) == np.uint64(_POSE_CHR)


def landmark_key_mask(keys: np.ndarray) -> np.ndarray:
    """Whether each key of a uint64 array is a landmark (symbol 'l'; a boolean array)."""
    return (np.asarray(keys, dtype=np.uint64) >> np.uint64(56)) == np.uint64(_LANDMARK_CHR)


def key_groups(groups: Dict[int, int]):
    """Build a KeyGroupMap for ISAM2.update's constrainedKeys (low groups go first)."""
    m = gtsam.KeyGroupMap()
    for k, g in groups.items():
        m.insert2(k, g)
    return m


def key_name(key: int) -> str:
    """Readable form of a key, e.g. 'x12'."""
    s = gtsam.Symbol(key)
    return f'{chr(s.chr())}{s.index()}'


def adjoint(T: np.ndarray) -> np.ndarray:  # noqa: N803
    """6x6 adjoint of a pose (tangent order [rotation, translation]), as Pose3.AdjointMap."""
    return np.asarray(pose3(T).AdjointMap())


def pose3(T: np.ndarray) -> gtsam.Pose3:  # noqa: N803
    """Pose3 from a 4x4 matrix."""
    return gtsam.Pose3(np.asarray(T, dtype=float))


def matrix(p: gtsam.Pose3) -> np.ndarray:
    """4x4 matrix of a Pose3."""
    return np.asarray(p.matrix())


def calibration(fx: float, fy: float, cx: float, cy: float) -> gtsam.Cal3_S2:
    """Pinhole calibration without skew."""
    return gtsam.Cal3_S2(fx, fy, 0.0, cx, cy)


def isam2(relinearize_threshold: float, relinearize_skip: int,
          landmark_threshold: Optional[float] = None,
          translation_threshold: Optional[float] = None) -> gtsam.ISAM2:
    """Create a fresh ISAM2 instance.

    Optional separate relinearize thresholds for landmarks and for pose translations (pose
    tangent order [rotation x3, translation x3]); without them one threshold serves all.
    """
    params = gtsam.ISAM2Params()
    if landmark_threshold is None and translation_threshold is None:
        params.setRelinearizeThreshold(relinearize_threshold)
    else:
        t = relinearize_threshold if translation_threshold is None else translation_threshold
        lm = relinearize_threshold if landmark_threshold is None else landmark_threshold
        th = gtsam.ISAM2ThresholdMap()
        th.insert(('x', np.r_[[relinearize_threshold] * 3, [t] * 3]))
        th.insert(('l', np.full(3, lm)))
        params.setRelinearizeThreshold(th)
    params.relinearizeSkip = relinearize_skip
    return gtsam.ISAM2(params)


def linearization_point_view(isam: gtsam.ISAM2) -> gtsam.Values:
    """Return a live Python view of iSAM2's linearization point; hold it while iSAM2 is used.

    A CustomFactor's Python function receives the Values it is evaluated at through pybind11,
    which copies a C++ object unknown to Python but passes the existing Python object where
    one wraps it. iSAM2 linearizes at its own linearization point, so without a live view
    every CustomFactor linearization copied every variable of the map: the cost of an update
    grew with (prior factors) x (variables). Measured on a 200-image map (92k factors): a
    fresh iSAM2 update took 3.2 s without the view and 0.58 s with it.
    """
    return isam.getLinearizationPoint()


def gaussian(sigmas: Sequence[float]) -> gtsam.noiseModel.Base:
    """Diagonal noise model."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=float))


def gaussian_cov(cov: np.ndarray) -> gtsam.noiseModel.Base:
    """Full-covariance noise model."""
    return gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, dtype=float))


def huber(sigma: float, dim: int, k: float) -> gtsam.noiseModel.Base:
    """Isotropic Huber-robust noise model."""
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k),
                                          gtsam.noiseModel.Isotropic.Sigma(dim, sigma))


def projection_factor(uv: np.ndarray, noise, pkey: int, lkey: int, cal: gtsam.Cal3_S2):
    """Reprojection factor of landmark ``lkey`` seen at ``uv`` by pose ``pkey``."""
    return gtsam.GenericProjectionFactorCal3_S2(np.asarray(uv, dtype=float), noise, pkey, lkey,
                                                cal)


def focal_key(cam_id: int) -> int:
    """Key of a camera's focal-length variable."""
    return gtsam.symbol('f', int(cam_id))


def focal_calibration(K: np.ndarray) -> gtsam.Cal3Bundler:  # noqa: N803
    """Single-focal calibration (no distortion) at K's mean focal and principal point."""
    return gtsam.Cal3Bundler(0.5 * (K[0, 0] + K[1, 1]), 0.0, 0.0, K[0, 2], K[1, 2])


def focal_prior(key: int, K: np.ndarray, sigma_px: float):  # noqa: N803
    """Weak prior on the focal, distortion held at zero."""
    return gtsam.PriorFactorCal3Bundler(key, focal_calibration(K), gaussian(
        [sigma_px, 1e-6, 1e-6]))


def projection_factor_with_focal(uv: np.ndarray, noise, pkey: int, lkey: int, fkey: int):
    """Reprojection factor whose calibration (focal) is a variable too."""
    return gtsam.GeneralSFMFactor2Cal3Bundler(gtsam.Point2(float(uv[0]), float(uv[1])), noise,
                                              pkey, lkey, fkey)


def focal_of(values: gtsam.Values, key: int) -> float:
    """Focal (px) of a focal variable in a solution."""
    return float(values.atCal3Bundler(key).fx())


def pose_prior(key: int, T: np.ndarray, sigmas: Sequence[float]):  # noqa: N803
    """Full pose prior; sigmas in the body tangent [rot, trans]."""
    return gtsam.PriorFactorPose3(key, pose3(T), gaussian(sigmas))


def translation_prior(key: int, xyz: np.ndarray, sigmas: Sequence[float]):
    """Prior on a pose's position in the map frame (GPSFactor)."""
    return gtsam.GPSFactor(key, np.asarray(xyz, dtype=float), gaussian(sigmas))


def point_prior(key: int, xyz: np.ndarray, sigma: float):
    """Prior on a landmark."""
    return gtsam.PriorFactorPoint3(key, np.asarray(xyz, dtype=float),
                                   gtsam.noiseModel.Isotropic.Sigma(3, sigma))


def custom_factor(noise, keys: Sequence[int], fn):
    """Wrap ``fn(this, values, jacobians)`` in a gtsam.CustomFactor."""
    return gtsam.CustomFactor(noise, list(keys), fn)


def graph(factors: Iterable) -> gtsam.NonlinearFactorGraph:
    """Collect factors into a NonlinearFactorGraph."""
    g = gtsam.NonlinearFactorGraph()
    for f in factors:
        g.add(f)
    return g


def values(items: Dict[int, object]) -> gtsam.Values:
    """Values from a dict key -> Pose3 or (3,) point."""
    v = gtsam.Values()
    for k, x in items.items():
        if isinstance(x, gtsam.Pose3):
            v.insert(k, x)
        else:
            v.insert(k, np.asarray(x, dtype=float))
    return v


def poses_and_points(vals: gtsam.Values):
    """All poses and landmarks of Values as arrays, in key order (one C++ pass each).

    Returns (pose keys (n,) uint64, poses (n, 4, 4), landmark keys (m,) uint64, points (m, 3)).
    Where Values holds other variables of those types, the arrays come key by key instead.
    """
    keys = np.array([int(k) for k in vals.keys()], dtype=np.uint64)
    top = keys >> np.uint64(56)
    pkeys, lkeys = keys[top == np.uint64(_POSE_CHR)], keys[top == np.uint64(_LANDMARK_CHR)]
    p12 = np.asarray(gtsam.utilities.extractPose3(vals)).reshape(-1, 12)
    xyz = np.asarray(gtsam.utilities.extractPoint3(vals)).reshape(-1, 3)
    if len(p12) == len(pkeys):
        T = np.zeros((len(pkeys), 4, 4))  # noqa: N806
        T[:, :3, :3] = p12[:, :9].reshape(-1, 3, 3)
        T[:, :3, 3] = p12[:, 9:]
        T[:, 3, 3] = 1.0
    else:
        T = np.stack([matrix(vals.atPose3(int(k))) for k in pkeys]).reshape(-1, 4, 4)  # noqa
    if len(xyz) != len(lkeys):
        xyz = np.array([vals.atPoint3(int(k)) for k in lkeys], dtype=float).reshape(-1, 3)
    return pkeys, T, lkeys, xyz


def value_of(vals: gtsam.Values, key: int):
    """Read a pose (Pose3) or landmark ((3,) array) from Values."""
    if is_pose_key(key):
        return vals.atPose3(key)
    return np.asarray(vals.atPoint3(key))


def batch_lm(g: gtsam.NonlinearFactorGraph, init: gtsam.Values, max_iterations: int,
             relative_tol: float = 1e-5, lambda_initial: float = 1e-5,
             lambda_max: float = 1e5, info: Optional[dict] = None,
             damped: Optional[Iterable[int]] = None) -> gtsam.Values:
    """Levenberg-Marquardt as gtsam does it (lambda x 10 / 10, plain damping); optimized Values.

    Written out instead of gtsam.LevenbergMarquardtOptimizer because that optimizer keeps its
    Values in C++, so each CustomFactor evaluation copies all of them into Python (see
    :func:`linearization_point_view`); here every Values is a Python object. Raises what
    gtsam raises. ``info``, when given, receives 'iterations' and 'error'. ``damped`` (default:
    all) are the variables that get the damping term: variables held by tight priors need
    none, and leaving them out saves a factor each per trial step.
    """
    x = gtsam.Values(init)
    err = g.error(x)
    zero = x.zeroVectors()
    keys = x.keys() if damped is None else [k for k in damped if x.exists(k)]
    dims = {k: zero.dim(k) for k in keys}
    lam = lambda_initial
    info = {} if info is None else info
    info.update(iterations=0, error=err)
    for _ in range(max_iterations):
        lin = g.linearize(x)
        while True:
            damped = lin.clone()
            for k, d in dims.items():
                damped.push_back(gtsam.JacobianFactor(k, np.sqrt(lam) * np.eye(d), np.zeros(d),
                                                      gtsam.noiseModel.Unit.Create(d)))
            x_new = x.retract(damped.optimize())
            err_new = g.error(x_new)
            if err_new <= err:
                break
            lam *= 10.0
            if lam > lambda_max:
                return x
        x, done = x_new, err - err_new <= relative_tol * err
        err, lam = err_new, max(lam / 10.0, 1e-12)
        info.update(iterations=info['iterations'] + 1, error=err)
        if done:
            break
    return x


def marginal_of(factors: gtsam.NonlinearFactorGraph, at: gtsam.Values, key: int) -> np.ndarray:
    """Marginal covariance of one variable of a (small) graph linearized at ``at``."""
    return np.asarray(gtsam.Marginals(factors, at).marginalCovariance(key))


def pose_marginals(factors: gtsam.NonlinearFactorGraph, at: gtsam.Values,
                   pose_keys: Sequence[int], other_keys: Sequence[int],
                   chunk_bytes: Optional[int] = None) -> Dict[int, np.ndarray]:
    """Marginal covariances of all ``pose_keys`` at once (Schur complement, one dense inverse).

    The factors are linearized at ``at``, every other variable is eliminated (for SfM the
    landmarks: independent given the poses), and the dense information matrix left on the
    poses is inverted; each pose gets its 6x6 block. Equal to iSAM2's marginals when ``at`` is
    its linearization point, and far cheaper than asking iSAM2 pose by pose once most poses
    share the root clique. Raises numpy's LinAlgError when the poses are not constrained
    (information not positive definite).

    Memory: the linearized factors, a few dense (6 x poses)^2 matrices, and the dense factor
    each eliminated landmark leaves on the k poses seeing it, (6 k + 1)^2 doubles: as much
    again as iSAM2's Bayes tree holds when all are eliminated at once. Where that sum is larger
    than two of the pose matrices plus 32 MiB, the landmarks are eliminated in chunks of 32 MiB
    (at least one pose matrix) of those factors, each chunk added into the poses' information
    before the next; ``chunk_bytes`` sets the chunk size instead.
    """
    lin = factors.linearize(at)
    col = {int(k): 6 * i for i, k in enumerate(pose_keys)}
    others = {int(k) for k in other_keys}
    groups: Dict[int, list] = {}  # eliminated variable -> the factors on it
    direct = []  # factors on poses only
    for i in range(lin.size()):
        f = lin.at(i)
        if f is None:  # a removed factor's slot
            continue
        mine = {int(k) for k in f.keys()} & others
        if len(mine) > 1:  # two eliminated variables in one factor: all of them at once
            groups, direct = {k: [] for k in others}, [lin.at(j) for j in range(lin.size())]
            break
        if mine:
            groups.setdefault(mine.pop(), []).append(f)
        else:
            direct.append(f)
    del lin
    size = {k: 8 * (6 * len(fs) + 1) ** 2 for k, fs in groups.items()}  # ~1 pose per factor
    dense = 8 * (6 * len(pose_keys)) ** 2
    total = sum(size.values())
    if chunk_bytes is not None:
        budget = chunk_bytes
    else:  # chunks only where they save memory
        budget = total if total <= 2 * dense + (32 << 20) else max(32 << 20, dense)
    chunks: List[List[int]] = [[]]
    used = 0
    for k in groups:
        if used + size[k] > budget and chunks[-1]:
            chunks.append([])
            used = 0
        chunks[-1].append(k)
        used += size[k]
    info = None
    for c, keys in enumerate(chunks):
        g = gtsam.GaussianFactorGraph()
        for k in keys:
            for f in groups.pop(k):
                g.push_back(f)
        if c == len(chunks) - 1:  # the factors on poses only pass through the last one
            for f in direct:
                if f is not None:
                    g.push_back(f)
            del direct
        rest = g.eliminatePartialSequential(_ordering(keys))[1] if keys else g
        del g
        info = _add_information(info, col, rest)
        del rest
    chol = np.linalg.cholesky(info)
    del info
    inv_chol = lower_triangular_inverse(chol)
    del chol
    out = {}
    for i, k in enumerate(pose_keys):  # Sigma = inv(L)^T inv(L); inv(L) is lower triangular
        cols = inv_chol[6 * i:, 6 * i:6 * i + 6]
        out[int(k)] = cols.T @ cols
    return out


def _add_information(info: Optional[np.ndarray], col: Dict[int, int],
                     graph: gtsam.GaussianFactorGraph) -> np.ndarray:
    """Return ``info`` plus the information of linear factors on poses (columns from ``col``).

    ``info`` None: a new matrix (the graph's own where it holds every pose).
    """
    n = 6 * len(col)
    key_set = graph.keys()  # held: iterating a temporary KeySet reads freed memory
    keys = sorted({int(k) for k in key_set}, key=col.__getitem__)
    if not keys:
        return np.zeros((n, n)) if info is None else info
    hessian = np.asarray(graph.augmentedHessian(_ordering(keys)))[:-1, :-1]
    if 6 * len(keys) == n:  # every pose, in order
        if info is None:
            return hessian
        info += hessian
        return info
    if info is None:
        info = np.zeros((n, n))
    idx = (np.array([col[k] for k in keys])[:, None] + np.arange(6)).ravel()
    info[np.ix_(idx, idx)] += hessian
    return info


def _ordering(keys: Iterable[int]) -> gtsam.Ordering:
    order = gtsam.Ordering()
    for k in keys:
        order.push_back(k)
    return order


def lower_triangular_inverse(lower: np.ndarray, leaf: int = 384) -> np.ndarray:
    """Invert a lower-triangular matrix by blocks (matrix products; numpy has no trtri).

    [[A, 0], [B, C]]^-1 = [[A^-1, 0], [-C^-1 B A^-1, C^-1]]; about a quarter of the time of
    numpy's general inverse at a few thousand rows.
    """
    k = lower.shape[0]
    if k <= leaf:
        return np.linalg.inv(lower)
    h = k // 2
    a_inv = lower_triangular_inverse(lower[:h, :h], leaf)
    c_inv = lower_triangular_inverse(lower[h:, h:], leaf)
    out = np.zeros_like(lower)
    out[:h, :h] = a_inv
    out[h:, h:] = c_inv
    out[h:, :h] = -c_inv @ (lower[h:, :h] @ a_inv)
    return out


def nearby_key(err: Exception) -> Optional[int]:
    """Return the key named in an IndeterminantLinearSystemException message, if any."""
    m = re.search(r'variable\s+(\d+)', str(err))
    return int(m.group(1)) if m else None


def brief(err: Exception) -> str:
    """One-line form of a GTSAM exception message."""
    return ' '.join(str(err).split())[:160]


def pose_exp(xi: np.ndarray) -> np.ndarray:
    """SE(3) exponential map of [rotation, translation] as a 4x4 matrix (Pose3.Expmap)."""
    return matrix(gtsam.Pose3.Expmap(np.asarray(xi, dtype=float)))


def rot_exp(w: np.ndarray) -> np.ndarray:
    """SO(3) exponential map."""
    return np.asarray(gtsam.Rot3.Expmap(np.asarray(w, dtype=float)).matrix())


def pose_cov_to_ros(cov_body: np.ndarray, R_map_cam: np.ndarray) -> np.ndarray:  # noqa: N803
    """Convert a Pose3 marginal (body [rot, trans]) to ROS order (x,y,z,rx,ry,rz), map frame.

    To first order a body perturbation [w, v] moves the position by R v and the rotation by
    R w in the map frame (T Exp(xi) = (R Exp(w), t + R v)).
    """
    R = np.asarray(R_map_cam, dtype=float)
    perm = np.zeros((6, 6))
    perm[0:3, 3:6] = np.eye(3)  # ROS position <- gtsam translation
    perm[3:6, 0:3] = np.eye(3)  # ROS rotation <- gtsam rotation
    A = np.zeros((6, 6))
    A[0:3, 0:3] = R
    A[3:6, 3:6] = R
    M = A @ perm
    out = M @ np.asarray(cov_body, dtype=float) @ M.T
    return 0.5 * (out + out.T)
