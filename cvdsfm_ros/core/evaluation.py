"""Score estimated camera poses against a dataset's ground truth.

The paper's metrics (CVD-SfM Sec. IV-C): a Kabsch-Umeyama similarity (Sim(3)) alignment of
the estimated camera centres to the true ones, the per-image position error after it
(min / mean / max, RMSE), coverage = estimated / input images per kind, and the mean
reprojection error when the caller knows it. In addition, since this project's poses are
georeferenced: the absolute error in the map frame without alignment (horizontal and
vertical, median and 95th percentile), the yaw error (median, wrapped to [0, 180] degrees;
see :func:`yaw_error_rad`) where the true rotation is known, and the calibration of the
reported covariances (fraction of images whose horizontal map-frame error lies inside the
k-sigma ellipse of the reported covariance, for a 2-D Gaussian 1 - exp(-k^2 / 2) = 39.3 /
86.5 / 98.9 %). All also per kind and per mode.

Coverage counts an image as estimated whatever its mode (registered, localized, prior_only,
gps); ``registered`` counts the images posed by reprojection: modes 'registered' and
'localized' (a revisit posed against the map without joining it). Estimates are matched to
images by name, by a "<vehicle>/<stamp_ns>" image id, else by stamp (TUM files have no
names). The yaw error needs the true rotation, so it is null on real sets whose ground truth
is GPS only.
"""

from __future__ import annotations

import json
import logging
import math
import re
from dataclasses import dataclass, field
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from cvdsfm_ros.core.poses_io import PoseEstimate
from cvdsfm_ros.core.types import AERIAL, GROUND, Dataset, Frame

logger = logging.getLogger(__name__)

_IMAGE_ID = re.compile(r'^(?P<vehicle>.*)/(?P<stamp>\d+)$')


@dataclass(frozen=True)
class EvalConfig:
    """Settings of the evaluation."""

    stamp_tolerance_ns: int = field(default=1_000_000, metadata={
        'help': 'largest stamp difference when matching an unnamed estimate to an image',
        'min': 0})
    sigma_levels: Tuple[float, ...] = field(default=(1.0, 2.0, 3.0), metadata={
        'help': 'k of the k-sigma ellipses whose coverage is reported'})
    percentile: float = field(default=95.0, metadata={
        'help': 'upper percentile of the absolute errors', 'min': 0.0, 'max': 100.0})
    min_alignment_points: int = field(default=3, metadata={
        'help': 'fewest estimates for a Sim(3) alignment', 'min': 3})


@dataclass
class Similarity:
    """``dst = scale * R @ src + t``."""

    scale: float
    R: np.ndarray  # noqa: N815
    t: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform (N, 3) points."""
        return self.scale * np.asarray(points, float) @ self.R.T + self.t


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Optional[Similarity]:
    """Least-squares similarity from ``src`` to ``dst`` (N, 3) (Umeyama 1991); None if undefined.

    Undefined for fewer than 3 points or when the source points all coincide.
    """
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    n = len(src)
    if n < 3 or src.shape != dst.shape:
        return None
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = float((xs ** 2).sum() / n)
    if var_s < 1e-18:
        return None
    cov = xd.T @ xs / n
    u, d, vt = np.linalg.svd(cov)
    e = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        e[2] = -1.0
    R = (u * e) @ vt  # noqa: N806
    s = float((d * e).sum() / var_s) if with_scale else 1.0
    return Similarity(s, R, mu_d - s * R @ mu_s)


def yaw_error_rad(R_est: np.ndarray, R_true: np.ndarray) -> float:  # noqa: N803
    """Return the yaw error of a camera: the turn about the vertical of R_est R_true^T (rad).

    That is what the yaw entry of a pose covariance describes (the rotation about the map's
    z axis, ROS order), at every tilt. The azimuth of the optical axis is not: a near-nadir
    camera's turns by a large angle for a small tilt error (0.5 deg of tilt across a camera
    3 deg from nadir: about 10 deg). Wrapped to (-pi, pi].
    """
    r = np.asarray(R_est, float) @ np.asarray(R_true, float).T
    return wrap_angle_rad(math.atan2(r[1, 0], r[0, 0]))


def wrap_angle_rad(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    w = math.atan2(math.sin(a), math.cos(a))
    return math.pi if w == -math.pi else w


def sigma_fraction_expected(k: float) -> float:
    """Probability that a 2-D Gaussian sample lies inside its k-sigma ellipse."""
    return 1.0 - math.exp(-0.5 * k * k)


def sigma_fraction_expected_1d(k: float) -> float:
    """Probability that a 1-D Gaussian sample lies within k sigma (68.3 / 95.4 / 99.7 %)."""
    return math.erf(k / math.sqrt(2.0))


@dataclass
class ImageResult:
    """Errors of one estimated image."""

    name: str
    kind: str
    mode: str
    gt_m: np.ndarray
    est_m: np.ndarray
    aligned_m: Optional[np.ndarray] = None
    aligned_error_m: Optional[float] = None
    horizontal_error_m: float = 0.0
    vertical_error_m: float = 0.0
    yaw_error_deg: Optional[float] = None
    mahalanobis_h: Optional[float] = None
    yaw_sigmas: Optional[float] = None  # |yaw error| / published yaw sigma


# ---------------------------------------------------------------------------------------------
# matching estimates to frames

def _index(dataset: Dataset):
    by_name = {f.name: f for f in dataset.frames}
    by_vs = {(f.vehicle, int(f.stamp_ns)): f for f in dataset.frames}
    return by_name, by_vs


def match_frame(est: PoseEstimate, dataset: Dataset, tol_ns: int,
                index=None) -> Optional[Frame]:
    """Find the frame of an estimate: by name, by "<vehicle>/<stamp>" image id, by stamp."""
    by_name, by_vs = index or _index(dataset)
    if est.name:
        f = by_name.get(est.name) or by_name.get(est.name.replace('\\', '/').split('/')[-1])
        if f is not None:
            return f
        m = _IMAGE_ID.match(est.name)
        if m and (m['vehicle'], int(m['stamp'])) in by_vs:
            return by_vs[(m['vehicle'], int(m['stamp']))]
    if est.stamp_ns is None or est.stamp_ns < 0:
        return None
    frames = dataset.frames
    if est.vehicle and any(f.vehicle == est.vehicle for f in frames):
        frames = [f for f in frames if f.vehicle == est.vehicle]
    if not frames:
        return None
    dts = np.abs(np.array([f.stamp_ns for f in frames], np.int64) - int(est.stamp_ns))
    best = int(np.argmin(dts))
    if dts[best] > tol_ns:
        return None
    if np.count_nonzero(dts == dts[best]) > 1:
        logger.warning('estimate at stamp %d matches several images; ignored', est.stamp_ns)
        return None
    return frames[best]


# ---------------------------------------------------------------------------------------------

def _stats(values: Sequence[float], pct: float) -> Dict[str, Optional[float]]:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], float)
    if v.size == 0:
        return {'min': None, 'mean': None, 'max': None, 'rmse': None, 'median': None,
                'p95': None, 'n': 0}
    return {'min': float(v.min()), 'mean': float(v.mean()), 'max': float(v.max()),
            'rmse': float(np.sqrt(np.mean(v ** 2))), 'median': float(np.median(v)),
            'p95': float(np.percentile(v, pct)), 'n': int(v.size)}


def _mahalanobis_h(d_en: np.ndarray, cov: Optional[np.ndarray]) -> Optional[float]:
    if cov is None:
        return None
    c = np.asarray(cov, float)[:2, :2]
    if not np.all(np.isfinite(c)):
        return None
    c = 0.5 * (c + c.T)
    if np.linalg.eigvalsh(c)[0] <= 0.0:
        return None
    return float(math.sqrt(d_en @ np.linalg.solve(c, d_en)))


@dataclass
class EvalReport:
    """Result of :func:`evaluate`; ``to_dict`` / ``to_json`` / ``to_markdown`` present it."""

    dataset: str
    images: List[ImageResult]
    input_frames: Dict[str, int]
    alignment: Optional[Similarity]
    reprojection_px: Optional[float] = None
    ignored: List[str] = field(default_factory=list)
    config: EvalConfig = field(default_factory=EvalConfig)

    # -- summaries ----------------------------------------------------------------------------
    def _block(self, images: List[ImageResult], n_input: Optional[int]) -> dict:
        pct = self.config.percentile
        aligned = _stats([r.aligned_error_m for r in images], pct)
        out = {
            'estimated': len(images),
            'registered': sum(r.mode in ('registered', 'localized') for r in images),
            'aligned_error_m': {k: aligned[k] for k in ('min', 'mean', 'max', 'rmse')},
            'absolute_horizontal_m': _pick(_stats([r.horizontal_error_m for r in images], pct)),
            'absolute_vertical_m': _pick(_stats([r.vertical_error_m for r in images], pct)),
            'yaw_error_deg': _pick(_stats([r.yaw_error_deg for r in images], pct)),
            'sigma_coverage': self._sigma([r.mahalanobis_h for r in images]),
            'yaw_sigma_coverage': self._sigma([r.yaw_sigmas for r in images],
                                              sigma_fraction_expected_1d),
        }
        if n_input is not None:
            out['input'] = n_input
            out['coverage'] = len(images) / n_input if n_input else None
        return out

    def _sigma(self, dists: Iterable[Optional[float]], expected=sigma_fraction_expected) -> dict:
        d = np.asarray([x for x in dists if x is not None], float)
        levels = self.config.sigma_levels
        return {
            'n': int(d.size),
            'fraction': {f'{k:g}': (float(np.mean(d <= k)) if d.size else None)
                         for k in levels},
            'expected': {f'{k:g}': expected(k) for k in levels},
        }

    def to_dict(self, include_images: bool = False) -> dict:
        """Everything as plain JSON-able values (None where undefined)."""
        total_in = sum(self.input_frames.values())
        total = self._block(self.images, total_in)
        per_kind = {k: self._block([r for r in self.images if r.kind == k],
                                   self.input_frames.get(k, 0)) for k in (AERIAL, GROUND)}
        modes = sorted({r.mode for r in self.images})
        per_mode = {m: self._block([r for r in self.images if r.mode == m], None)
                    for m in modes}
        a = self.alignment
        out = {
            'dataset': self.dataset,
            'input': total_in,
            'registered': total['registered'],
            'estimated': total['estimated'],
            'coverage': {AERIAL: per_kind[AERIAL]['coverage'],
                         GROUND: per_kind[GROUND]['coverage'], 'total': total['coverage']},
            'aligned_error_m': total['aligned_error_m'],
            'absolute_horizontal_m': total['absolute_horizontal_m'],
            'absolute_vertical_m': total['absolute_vertical_m'],
            'yaw_error_deg': total['yaw_error_deg'],
            'sigma_coverage': total['sigma_coverage'],
            'yaw_sigma_coverage': total['yaw_sigma_coverage'],
            'reprojection_px': self.reprojection_px,
            'alignment': None if a is None else {
                'scale': a.scale, 'R': a.R.tolist(), 't_m': a.t.tolist()},
            'per_kind': per_kind,
            'per_mode': per_mode,
            'ignored': list(self.ignored),
        }
        if include_images:
            out['images'] = [{
                'name': r.name, 'kind': r.kind, 'mode': r.mode, 'gt_m': r.gt_m.tolist(),
                'est_m': r.est_m.tolist(),
                'aligned_m': None if r.aligned_m is None else r.aligned_m.tolist(),
                'aligned_error_m': r.aligned_error_m, 'horizontal_error_m': r.horizontal_error_m,
                'vertical_error_m': r.vertical_error_m, 'yaw_error_deg': r.yaw_error_deg,
                'mahalanobis_h': r.mahalanobis_h, 'yaw_sigmas': r.yaw_sigmas}
                for r in self.images]
        return _clean(out)

    def to_json(self, include_images: bool = False, indent: Optional[int] = 2) -> str:
        """Return the report as one strict JSON object (null, never NaN)."""
        return json.dumps(self.to_dict(include_images), indent=indent, allow_nan=False)

    def to_markdown(self) -> str:
        """Tables in the style of the paper's Table I, per kind, total and per mode."""
        return render_markdown(self.to_dict())


def _pick(s: dict) -> dict:
    return {'median': s['median'], 'p95': s['p95'], 'mean': s['mean'], 'max': s['max']}


def _clean(v):
    """Replace non-finite floats by None, numpy scalars by Python ones."""
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, (np.floating, float)):
        return float(v) if np.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


# ---------------------------------------------------------------------------------------------

def evaluate(estimates: Sequence[PoseEstimate], dataset: Dataset,
             reprojection_px: Optional[float] = None,
             config: EvalConfig = EvalConfig()) -> EvalReport:
    """Score estimates against the dataset's ground truth positions (and rotations if known)."""
    truth = [f for f in dataset.frames if f.gt_enu_m is not None and
             np.all(np.isfinite(f.gt_enu_m))]
    if len(truth) < len(dataset.frames):
        logger.warning('%d images of %s have no ground truth; left out',
                       len(dataset.frames) - len(truth), dataset.name)
    truth_names = {f.name for f in truth}
    index = _index(dataset)
    matched: Dict[str, Tuple[Frame, PoseEstimate]] = {}
    ignored: List[str] = []
    repeated: Dict[str, int] = {}
    for est in estimates:
        label = est.name or f'{est.vehicle}@{est.stamp_ns}'
        pos = np.asarray(est.position_m, float).reshape(-1)
        if pos.size != 3 or not np.all(np.isfinite(pos)):
            logger.warning('estimate %s has no finite position; ignored', label)
            ignored.append(label)
            continue
        f = match_frame(est, dataset, config.stamp_tolerance_ns, index)
        if f is None or f.name not in truth_names:
            ignored.append(label)
            continue
        if f.name in matched:
            repeated[f.name] = repeated.get(f.name, 0) + 1
        matched[f.name] = (f, est)
    if repeated:  # one line: a recorded pose topic repeats every refinement of an image
        logger.info('%d image(s) estimated more than once (%d repeats, e.g. %s); the last '
                    'estimate of each counts', len(repeated), sum(repeated.values()),
                    next(iter(repeated)))
    if ignored:
        logger.warning('%d estimate(s) match no image of %s with ground truth and are ignored '
                       '(e.g. %s)', len(ignored), dataset.name, ignored[0])
    order = [f.name for f in truth if f.name in matched]
    gt = np.array([matched[n][0].gt_enu_m for n in order], float).reshape(-1, 3)
    est_p = np.array([matched[n][1].position_m for n in order], float).reshape(-1, 3)
    sim = None
    if len(order) >= config.min_alignment_points:
        sim = umeyama(est_p, gt)
    if sim is None:
        logger.info('Sim(3) alignment undefined for %d estimate(s)', len(order))
    aligned = sim.apply(est_p) if sim is not None else None
    images = []
    for i, name in enumerate(order):
        f, est = matched[name]
        d = est_p[i] - gt[i]
        yaw = yaw_sigmas = None
        if est.R_map_cam is not None and f.T_map_cam is not None:
            dy = yaw_error_rad(np.asarray(est.R_map_cam), np.asarray(f.T_map_cam)[:3, :3])
            yaw = abs(math.degrees(dy))
            var = est.var_yaw_rad2
            if var is not None and np.isfinite(var) and var > 0:
                yaw_sigmas = abs(dy) / math.sqrt(var)
        images.append(ImageResult(
            name=name, kind=f.kind, mode=est.mode or 'registered', gt_m=gt[i], est_m=est_p[i],
            aligned_m=None if aligned is None else aligned[i],
            aligned_error_m=None if aligned is None else float(np.linalg.norm(aligned[i] - gt[i])),
            horizontal_error_m=float(np.hypot(d[0], d[1])), vertical_error_m=float(abs(d[2])),
            yaw_error_deg=yaw, mahalanobis_h=_mahalanobis_h(d[:2], est.cov_xyz),
            yaw_sigmas=yaw_sigmas))
    counts = {k: sum(f.kind == k for f in truth) for k in (AERIAL, GROUND)}
    if reprojection_px is not None and not np.isfinite(reprojection_px):
        reprojection_px = None
    return EvalReport(dataset.name, images, counts, sim, reprojection_px, ignored, config)


# ---------------------------------------------------------------------------------------------
# markdown

def _f(v: Optional[float], digits: int = 2) -> str:
    return '-' if v is None else f'{v:.{digits}f}'


def _pct(v: Optional[float]) -> str:
    return '-' if v is None else f'{100.0 * v:.2f}%'


def _row(label: str, b: dict) -> str:
    a, h, z, y = (b['aligned_error_m'], b['absolute_horizontal_m'], b['absolute_vertical_m'],
                  b['yaw_error_deg'])
    sig_txt, yaw_txt = (_shares(b[k]) for k in ('sigma_coverage', 'yaw_sigma_coverage'))
    return (f"| {label} | {b.get('input', '-')} | {b['estimated']} | {b['registered']} | "
            f"{_pct(b.get('coverage'))} | {_f(a['min'])} / {_f(a['mean'])} / {_f(a['max'])} | "
            f"{_f(a['rmse'])} | {_f(h['median'])} / {_f(h['p95'])} | "
            f"{_f(z['median'])} / {_f(z['p95'])} | {_f(y['median'], 1)} | {sig_txt} | "
            f"{yaw_txt} |")


def _shares(sig: dict) -> str:
    if not sig['n']:
        return '-'
    return ' / '.join(f'{100 * v:.0f}' for v in sig['fraction'].values())


def render_markdown(d: dict) -> str:
    """Render :meth:`EvalReport.to_dict` as markdown tables (kinds + total, then modes)."""
    head = ('| subset | input | estimated | registered | coverage | '
            'aligned error min / mean / max (m) | aligned RMSE (m) | '
            'abs. horizontal median / p95 (m) | abs. vertical median / p95 (m) | '
            'yaw median (deg) | in 1/2/3 sigma (%) | yaw in 1/2/3 sigma (%) |')
    rule = '|' + '---|' * 12
    lines = [f"### {d['dataset']}", '', head, rule]
    for kind in (AERIAL, GROUND):
        b = d['per_kind'][kind]
        if b.get('input') or b['estimated']:
            lines.append(_row(kind, b))
    lines.append(_row('**total**', {**d, 'input': d['input'],
                                    'coverage': d['coverage']['total']}))
    if d['per_mode']:
        lines += ['', head.replace('| subset |', '| mode |'), rule]
        lines += [_row(m, b) for m, b in d['per_mode'].items()]
    exp = ' / '.join(f'{100 * v:.1f}' for v in d['sigma_coverage']['expected'].values())
    exp1 = ' / '.join(f'{100 * v:.1f}' for v in d['yaw_sigma_coverage']['expected'].values())
    a = d['alignment']
    lines += ['', f"mean reprojection error: {_f(d['reprojection_px'], 3)} px; "
              f"Sim(3) scale: {_f(a and a['scale'], 4)}; "
              f'sigma coverage expected for a calibrated 2-D Gaussian: {exp} % '
              f'(yaw, 1-D: {exp1} %)']
    if d['ignored']:
        lines.append(f"ignored estimates (no matching image): {len(d['ignored'])}")
    return '\n'.join(lines) + '\n'
