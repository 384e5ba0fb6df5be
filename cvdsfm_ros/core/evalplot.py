"""Top-view plot of an evaluation: truth, estimates and their errors over the satellite image.

The raster (GeoTIFF, any projected CRS) is placed in the ENU map frame through the affine map
fitted to three of its corners converted with :meth:`LocalFrame.crs_to_enu`, so the small
rotation between UTM grid north and true north is drawn correctly. Without a raster (or
without rasterio) the plot is drawn on a blank background.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from cvdsfm_ros.core.evaluation import EvalReport
from cvdsfm_ros.core.types import AERIAL, Dataset

logger = logging.getLogger(__name__)

MARKERS = {AERIAL: '^'}  # everything else: 'o'


@dataclass(frozen=True)
class PlotConfig:
    """Appearance of the top view."""

    max_raster_px: int = field(default=2000, metadata={
        'help': 'longest side the background raster is downsampled to', 'min': 64})
    margin_m: float = field(default=10.0, metadata={
        'help': 'space around the plotted positions', 'min': 0.0})
    frame: str = field(default='auto', metadata={
        'help': 'estimates drawn in the map frame, after the Sim(3) alignment, or auto',
        'choices': ('auto', 'map', 'aligned')})
    colormap: str = field(default='plasma', metadata={'help': 'matplotlib colour map'})
    figure_size_in: Tuple[float, float] = field(default=(9.0, 8.0), metadata={
        'help': 'figure width and height, inches'})
    dpi: int = field(default=120, metadata={'help': 'PNG resolution', 'min': 30})


def _background(ax, ortho: Path, dataset: Dataset, cfg: PlotConfig) -> bool:
    """Draw the raster in ENU; False (and a log line) when it cannot be read."""
    try:
        import rasterio
        from matplotlib.transforms import Affine2D
    except ImportError as e:
        logger.warning('no background: %s', e)
        return False
    try:
        with rasterio.open(ortho) as src:
            step = max(1, int(np.ceil(max(src.width, src.height) / cfg.max_raster_px)))
            h, w = int(np.ceil(src.height / step)), int(np.ceil(src.width / step))
            bands = list(range(1, min(src.count, 4) + 1))
            img = src.read(bands, out_shape=(len(bands), h, w))
            tf, crs = src.transform, src.crs
            cols = np.array([0.0, src.width, 0.0])
            rows = np.array([0.0, 0.0, src.height])
            xs = tf.a * cols + tf.b * rows + tf.c
            ys = tf.d * cols + tf.e * rows + tf.f
        e, n, _ = dataset.frame.crs_to_enu(crs.to_wkt(), np.asarray(xs), np.asarray(ys))
    except Exception as ex:  # unreadable raster: the plot is still useful without it
        logger.warning('no background from %s: %s', ortho, ex)
        return False
    img = np.moveaxis(img, 0, -1)
    if img.shape[2] == 2:
        img = img[..., :1]
    if img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    if img.dtype != np.uint8:
        lo, hi = np.nanpercentile(img[..., :3], (1, 99))
        img = np.clip((img - lo) / max(hi - lo, 1e-9), 0, 1)
    # pixel (c, r) of the downsampled image -> ENU
    ex_, ey_ = (e[1] - e[0]) / w, (n[1] - n[0]) / w
    fx_, fy_ = (e[2] - e[0]) / h, (n[2] - n[0]) / h
    mat = np.array([[ex_, fx_, e[0]], [ey_, fy_, n[0]], [0, 0, 1]])
    ax.imshow(img, extent=(0, w, h, 0), transform=Affine2D(mat) + ax.transData,
              interpolation='bilinear', zorder=0)
    return True


def _choose_frame(report: EvalReport, cfg: PlotConfig) -> str:
    if cfg.frame != 'auto':
        return cfg.frame if report.alignment is not None else 'map'
    a = report.alignment
    if a is None:
        return 'map'
    d = report.to_dict()
    abs_med = d['absolute_horizontal_m']['median'] or 0.0
    al_mean = d['aligned_error_m']['mean'] or 0.0
    # an estimate that is not georeferenced (e.g. a plain SfM model) is only meaningful aligned
    return 'aligned' if abs(a.scale - 1.0) > 0.05 or abs_med > 5.0 * (al_mean + 1.0) else 'map'


def plot_top_view(report: EvalReport, dataset: Dataset, path: Path,
                  config: PlotConfig = PlotConfig(), title: Optional[str] = None) -> Path:
    """Write a PNG top view of truth vs estimates, errors coloured, per-kind markers."""
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    frame = _choose_frame(report, config)
    fig = Figure(figsize=config.figure_size_in)  # no pyplot: no global backend state
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    gts = np.array([f.gt_enu_m[:2] for f in dataset.frames if f.gt_enu_m is not None])
    if dataset.ortho_path is not None and Path(dataset.ortho_path).is_file():
        _background(ax, Path(dataset.ortho_path), dataset, config)
    imgs = report.images
    if frame == 'aligned':
        est = np.array([r.aligned_m[:2] for r in imgs]).reshape(-1, 2)
        err = np.array([r.aligned_error_m for r in imgs], float)
        label = 'error after Sim(3) alignment (m)'
    else:
        est = np.array([r.est_m[:2] for r in imgs]).reshape(-1, 2)
        err = np.array([r.horizontal_error_m for r in imgs], float)
        label = 'horizontal error in the map frame (m)'
    truth = np.array([r.gt_m[:2] for r in imgs]).reshape(-1, 2)
    norm = Normalize(0.0, float(err.max()) if err.size and err.max() > 0 else 1.0)
    cmap = matplotlib.colormaps[config.colormap]
    if len(gts):
        ax.scatter(gts[:, 0], gts[:, 1], s=14, facecolors='none', edgecolors='0.35',
                   linewidths=0.8, label='ground truth (all images)', zorder=2)
    if len(imgs):
        segs = np.stack([truth, est], axis=1)
        ax.add_collection(LineCollection(segs, colors=cmap(norm(err)), linewidths=1.5,
                                         zorder=3))
        kinds = np.array([r.kind for r in imgs])
        for kind in sorted(set(kinds)):
            sel = kinds == kind
            ax.scatter(est[sel, 0], est[sel, 1], c=err[sel], cmap=cmap, norm=norm,
                       marker=MARKERS.get(kind, 'o'), s=36, edgecolors='k', linewidths=0.5,
                       label=f'estimate ({kind})', zorder=4)
    sm = ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=ax, shrink=0.8, label=label)
    pts = np.concatenate([p for p in (gts, est) if len(p)]) if len(gts) or len(est) else None
    if pts is not None:
        lo, hi = pts.min(0) - config.margin_m, pts.max(0) + config.margin_m
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    ax.set_aspect('equal')
    ax.set_xlabel('east (m)')
    ax.set_ylabel('north (m)')
    d = report.to_dict()
    cov = d['coverage']['total']
    mean = d['aligned_error_m']['mean']
    ax.set_title(title or (f'{dataset.name}: coverage '
                           f'{"-" if cov is None else f"{100 * cov:.1f}%"}, mean aligned error '
                           f'{"-" if mean is None else f"{mean:.2f} m"} ({frame} frame)'))
    ax.legend(loc='best', fontsize=8)
    path = Path(path)
    fig.savefig(path, dpi=config.dpi, bbox_inches='tight')
    return path
