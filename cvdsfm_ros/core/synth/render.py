"""Vectorized numpy ray casting of a synthetic world: ground plane + axis-aligned boxes.

Rays are cast in the layout frame (boxes axis-aligned) in row bands of about
``config.chunk_rays`` rays. Each box is tested only against the rays of its screen-space
bounding rectangle (perspective or parallel projection of its corners), which keeps the cost
per image near one slab test per covered pixel. Hit points are coloured by the prefiltered
materials with a filter width equal to the pixel footprint on the surface.
"""

from __future__ import annotations

from typing import List, Optional, Tuple

import numpy as np

from cvdsfm_ros.core.synth import materials
from cvdsfm_ros.core.synth.scene import FACE_NORMALS, GROUND_FACE, Scene
from cvdsfm_ros.core.types import Intrinsics

F32 = np.float32
Rect = Optional[Tuple[int, int, int, int]]  # row0, row1, col0, col1; None = whole block
EPS_T = 1e-4
SHADOW_OFFSET_M = 2e-3
MIN_COS = 0.02


def cast_block(scene: Scene, o: np.ndarray, d: np.ndarray,
               rects: List[Rect]) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit of rays (h, w) with the ground and the boxes.

    ``o`` is one origin (3,) or one per ray (h, w, 3), ``d`` unit directions (h, w, 3), both in
    the layout frame; ``rects[b]`` is the part of the block box b can be hit in (an empty
    rectangle skips the box). Returns the distance t (inf: no hit), box index (-1: ground or
    nothing) and face id per ray.
    """
    h, w = d.shape[:2]
    oz = o[2] if o.ndim == 1 else o[..., 2]
    down = d[..., 2] < -1e-9
    with np.errstate(divide='ignore', invalid='ignore'):
        t = np.where(down & (oz > 0), -oz / d[..., 2], np.inf).astype(F32)
        safe = np.where(np.abs(d) < 1e-12, F32(1e-12), d)
        inv = (F32(1) / safe).astype(F32)
    box = np.full((h, w), -1, np.int32)
    face = np.full((h, w), GROUND_FACE, np.int8)
    for b, rect in enumerate(rects):
        r0, r1, c0, c1 = (0, h, 0, w) if rect is None else rect
        if r1 <= r0 or c1 <= c0:
            continue
        inv_b = inv[r0:r1, c0:c1]
        o_b = o if o.ndim == 1 else o[r0:r1, c0:c1]
        t0 = (scene.box_lo[b] - o_b) * inv_b
        t1 = (scene.box_hi[b] - o_b) * inv_b
        tn = np.minimum(t0, t1)
        t_enter = tn.max(axis=-1)
        t_exit = np.maximum(t0, t1).min(axis=-1)
        t_view = t[r0:r1, c0:c1]
        hit = (t_enter <= t_exit) & (t_enter > EPS_T) & (t_enter < t_view)
        if not hit.any():
            continue
        axis = tn[hit].argmax(axis=-1)
        positive = np.take_along_axis(d[r0:r1, c0:c1][hit], axis[:, None], 1)[:, 0] > 0
        t_view[hit] = t_enter[hit]
        box[r0:r1, c0:c1][hit] = b
        face[r0:r1, c0:c1][hit] = (2 * axis + (~positive)).astype(np.int8)
    return t, box, face


def box_corners(scene: Scene) -> np.ndarray:
    """Return the 8 corners (B, 8, 3) of every box."""
    lo, hi = scene.box_lo.astype(float), scene.box_hi.astype(float)
    sel = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], bool)
    return np.where(sel[None], hi[:, None], lo[:, None])


def _rects_from_pixels(rows: np.ndarray, cols: np.ndarray, valid: np.ndarray,
                       shape: Tuple[int, int], margin: int = 2) -> np.ndarray:
    """Integer bounding rectangles (B, 4) of projected corners; whole image where invalid."""
    h, w = shape
    r0 = np.floor(rows.min(axis=1)) - margin
    r1 = np.ceil(rows.max(axis=1)) + margin + 1
    c0 = np.floor(cols.min(axis=1)) - margin
    c1 = np.ceil(cols.max(axis=1)) + margin + 1
    out = np.stack([np.clip(r0, 0, h), np.clip(r1, 0, h), np.clip(c0, 0, w),
                    np.clip(c1, 0, w)], axis=1)
    out[~valid] = (0, h, 0, w)
    return out.astype(int)


def _band_rects(rects: np.ndarray, row0: int, row1: int) -> List[Rect]:
    """Clip image rectangles to a band of rows, in band coordinates."""
    out: List[Rect] = []
    for r0, r1, c0, c1 in rects:
        a, b = max(r0, row0), min(r1, row1)
        out.append((a - row0, b - row0, c0, c1) if b > a else (0, 0, 0, 0))
    return out


def _lit(scene: Scene, p: np.ndarray, face: np.ndarray, rects: Optional[List[Rect]] = None
         ) -> np.ndarray:
    """1 where points (h, w, 3) on faces (h, w) see the sun, else 0 (cast shadows)."""
    sun = scene.sun_layout.astype(F32)
    if sun[2] <= 0:
        return np.zeros(p.shape[:-1], F32)
    origin = (p + FACE_NORMALS[face] * F32(SHADOW_OFFSET_M)).astype(F32)
    d = np.broadcast_to(sun, origin.shape).astype(F32)
    rects = [None] * len(scene.box_lo) if rects is None else rects
    t, _, _ = cast_block(scene, origin, d, rects)
    return (~np.isfinite(t)).astype(F32)


def shade_hits(scene: Scene, o: np.ndarray, d: np.ndarray, t: np.ndarray, box: np.ndarray,
               face: np.ndarray, w: np.ndarray, lit: Optional[np.ndarray] = None
               ) -> np.ndarray:
    """Colour (N, 3) float of flat lists of rays given their hits, filter widths, sunlight."""
    rgb = np.empty((len(d), 3), F32)
    hit = np.isfinite(t)
    if (~hit).any():
        rgb[~hit] = materials.sky(d[~hit])
    if hit.any():
        p = hit_points(o, d, t)[hit]
        alb = materials.surface_albedo(scene, p, box[hit], face[hit], w[hit])
        sun = np.ones(len(p), F32) if lit is None else lit[hit]
        rgb[hit] = materials.shade(scene, alb, face[hit], sun)
    return rgb


def hit_points(o: np.ndarray, d: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points o + t d (rays without a hit give their origin)."""
    tt = np.where(np.isfinite(t), t, 0).astype(F32)
    return (o + d * tt[..., None]).astype(F32)


def footprint(scene: Scene, d: np.ndarray, t: np.ndarray, face: np.ndarray,
              perp_m_per_m: np.ndarray) -> np.ndarray:
    """Texture filter width (m) of rays: pixel spacing at the hit, stretched by obliquity."""
    cos = np.abs(np.einsum('ij,ij->i', d, FACE_NORMALS[face]))
    stretch = np.maximum(cos, MIN_COS) ** -F32(scene.config.footprint_anisotropy)
    tt = np.where(np.isfinite(t), t, 0)
    return (tt * perp_m_per_m * stretch).astype(F32)


# Corner index pairs of the 12 edges of a box (corners differ in one bit).
BOX_EDGES = np.array([(i, i | (1 << k)) for i in range(8) for k in range(3) if not i & (1 << k)])
NEAR_M = 0.05


def _project_clipped(pc: np.ndarray, fx: float, fy: float, cx: float, cy: float
                     ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project box corners in front of the camera and the edges' near-plane crossings.

    Returns pixel rows and columns (B, 20) (hidden points repeat a visible one) and whether
    any part of each box is in front of the near plane.
    """
    z = pc[..., 2]
    a, b = pc[:, BOX_EDGES[:, 0]], pc[:, BOX_EDGES[:, 1]]
    za, zb = a[..., 2], b[..., 2]
    crosses = (za - NEAR_M) * (zb - NEAR_M) < 0
    with np.errstate(divide='ignore', invalid='ignore'):
        s = np.where(crosses, (NEAR_M - za) / (zb - za), 0.0)
    cut = a + (b - a) * s[..., None]
    pts = np.concatenate([pc, cut], axis=1)
    ok = np.concatenate([z >= NEAR_M, crosses], axis=1)
    valid = ok.any(axis=1)
    first = np.argmax(ok, axis=1)
    fill = pts[np.arange(len(pts)), first]
    pts = np.where(ok[..., None], pts, fill[:, None])
    zz = np.maximum(pts[..., 2], NEAR_M)
    return fy * pts[..., 1] / zz + cy, fx * pts[..., 0] / zz + cx, valid


def render_view(scene: Scene, intrinsics: Intrinsics,
                T_map_cam: np.ndarray) -> np.ndarray:  # noqa: N803
    """Render a pinhole view (optical frame: z forward, x right, y down) as RGB uint8."""
    cfg = scene.config
    ss = cfg.supersample
    W, H = intrinsics.width_px * ss, intrinsics.height_px * ss  # noqa: N806
    fx, fy = intrinsics.fx_px * ss, intrinsics.fy_px * ss
    cx = (intrinsics.cx_px + 0.5) * ss - 0.5
    cy = (intrinsics.cy_px + 0.5) * ss - 0.5
    R_layout_map = scene.R_map_layout.T  # noqa: N806
    R_lc = (R_layout_map @ np.asarray(T_map_cam, float)[:3, :3])  # noqa: N806
    c = R_layout_map @ np.asarray(T_map_cam, float)[:3, 3]
    # Screen-space rectangles of the boxes, clipped at a near plane.
    rows, cols, valid = _project_clipped((box_corners(scene) - c) @ R_lc, fx, fy, cx, cy)
    rects = _rects_from_pixels(rows, cols, valid, (H, W))
    rects[~valid] = 0
    band = max(1, cfg.chunk_rays // W)
    out = np.empty((H, W, 3), F32)
    o = c.astype(F32)
    cols = np.arange(W, dtype=F32)
    for row0 in range(0, H, band):
        row1 = min(H, row0 + band)
        rows = np.arange(row0, row1, dtype=F32)
        dc = np.empty((row1 - row0, W, 3), F32)
        dc[..., 0] = ((cols - cx) / fx)[None, :]
        dc[..., 1] = ((rows - cy) / fy)[:, None]
        dc[..., 2] = 1
        norm = np.linalg.norm(dc, axis=-1, keepdims=True)
        dc /= norm
        d = (dc @ R_lc.T.astype(F32)).astype(F32)
        t, box, face = cast_block(scene, o, d, _band_rects(rects, row0, row1))
        n = d.shape[0] * W
        d, t, box, face = d.reshape(n, 3), t.ravel(), box.ravel(), face.ravel().astype(int)
        w = footprint(scene, d, t, face, dc[..., 2].ravel() / F32(fx))
        lit = None
        if cfg.camera_shadows:
            lit = _lit(scene, hit_points(o, d, t)[None], face[None])[0]
        out[row0:row1] = shade_hits(scene, o, d, t, box, face, w, lit).reshape(-1, W, 3)
    if ss > 1:
        out = out.reshape(intrinsics.height_px, ss, intrinsics.width_px, ss, 3).mean((1, 3))
    return np.round(out * 255).astype(np.uint8)


def render_nadir(scene: Scene, e_m: np.ndarray, n_m: np.ndarray, m_per_px: float,
                 shadows: float = 0.0) -> np.ndarray:
    """Colours (..., 3) float of the scene seen straight down at ENU points (e, n).

    ``e_m`` and ``n_m`` are 2-D grids (h, w) of ground positions (an orthophoto's pixel
    centres); ``m_per_px`` is the filter width. Boxes are culled by the affine map from layout
    coordinates to grid indices fitted on the grid's corners.
    """
    e_m, n_m = np.atleast_2d(e_m), np.atleast_2d(n_m)
    h, w = e_m.shape
    pts = np.stack([e_m, n_m, np.zeros_like(e_m)], axis=-1)
    lay = scene.enu_to_layout(pts).astype(F32)
    top = F32(scene.max_height_m + 10.0)
    o = lay.copy()
    o[..., 2] = top
    d = np.zeros_like(o)
    d[..., 2] = -1
    rects = _parallel_rects(scene, lay, None)
    shadow_rects = _parallel_rects(scene, lay, scene.sun_layout) if shadows > 0 else None
    band = max(1, scene.config.chunk_rays // w)
    out = np.empty((h, w, 3), F32)
    for row0 in range(0, h, band):
        row1 = min(h, row0 + band)
        ob, db = o[row0:row1], d[row0:row1]
        t, box, face = cast_block(scene, ob, db, _band_rects(rects, row0, row1))
        n = (row1 - row0) * w
        lit = None
        if shadow_rects is not None:
            sun = _lit(scene, hit_points(ob, db, t), face.astype(int),
                       _band_rects(shadow_rects, row0, row1))
            lit = (1 - F32(shadows) * (1 - sun)).ravel()
        face = face.ravel().astype(int)
        wpx = np.full(n, F32(m_per_px))
        out[row0:row1] = shade_hits(scene, ob.reshape(n, 3), db.reshape(n, 3), t.ravel(),
                                    box.ravel(), face, wpx, lit).reshape(-1, w, 3)
    return out


def _parallel_rects(scene: Scene, lay: np.ndarray, shadow_dir: Optional[np.ndarray]
                    ) -> np.ndarray:
    """Grid rectangles of every box under a vertical projection (plus its sun shadow)."""
    h, w = lay.shape[:2]
    if h < 2 or w < 2 or len(scene.box_lo) == 0:
        return np.tile([0, h, 0, w], (len(scene.box_lo), 1))
    # Affine map layout (x, y) -> (row, col) through three grid corners.
    src = np.array([[lay[0, 0, 0], lay[0, 0, 1], 1], [lay[0, -1, 0], lay[0, -1, 1], 1],
                    [lay[-1, 0, 0], lay[-1, 0, 1], 1]], float)
    dst = np.array([[0, 0], [0, w - 1], [h - 1, 0]], float)
    A = np.linalg.solve(src, dst)  # noqa: N806
    corners = box_corners(scene)
    xy = corners[..., :2]
    if shadow_dir is not None and shadow_dir[2] > 0:
        shift = corners[..., 2:3] / float(shadow_dir[2]) * np.asarray(shadow_dir[:2], float)
        xy = np.concatenate([xy, xy - shift], axis=1)
    rc = np.concatenate([xy, np.ones(xy.shape[:2] + (1,))], axis=-1) @ A
    return _rects_from_pixels(rc[..., 0], rc[..., 1], np.ones(len(rc), bool), (h, w))
