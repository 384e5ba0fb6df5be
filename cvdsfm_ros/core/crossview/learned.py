"""A compact geometry-guided cross-view network after Shi et al. (ICCV 2023).

Differences from the paper's model, by necessity: a small CNN backbone trained from scratch
replaces the unobtainable VGG16 weights, one self- plus cross-attention block replaces the
transformer stack, and the neural rotation optimizer is a regression head on the pair
(BEV features de-rotated by the heading prior, satellite features). Kept: ground features
projected to an overhead map by the ground-plane homography (grid_sample), translation from
dense correlation of the overhead map with the satellite feature map, and an uncertainty map
of the satellite that down-weights impossible positions.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path
from typing import Dict, Optional

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812

from cvdsfm_ros.core.crossview.config import LearnedConfig
from cvdsfm_ros.core.crossview.types import CrossViewEstimate, CrossViewError, wrap_angle
from cvdsfm_ros.core.tiles import Tile
from cvdsfm_ros.core.types import Intrinsics

LOG = logging.getLogger(__name__)
NAME = 'learned'
STRIDE = 4  # backbone output stride


def _backbone(c_out: int) -> nn.Sequential:
    c = max(c_out // 2, 4)
    return nn.Sequential(
        nn.Conv2d(3, c, 5, stride=2, padding=2), nn.BatchNorm2d(c), nn.ReLU(inplace=True),
        nn.Conv2d(c, c_out, 3, stride=2, padding=1), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, padding=1))


class CrossViewNet(nn.Module):
    """Ground image + satellite crop -> yaw, probability map of the camera position."""

    def __init__(self, config: Optional[LearnedConfig] = None) -> None:
        super().__init__()
        self.config = cfg = config or LearnedConfig()
        c = cfg.feature_channels
        self.ground_enc = _backbone(c)
        self.sat_enc = _backbone(c)
        self.self_attn = nn.MultiheadAttention(c, cfg.attention_heads, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(c, cfg.attention_heads, batch_first=True)
        self.norm1, self.norm2 = nn.LayerNorm(c), nn.LayerNorm(c)
        self.rot_head = nn.Sequential(nn.Conv2d(2 * c, c, 3, stride=2, padding=1),
                                      nn.ReLU(inplace=True), nn.AdaptiveAvgPool2d(1),
                                      nn.Flatten(), nn.Linear(c, 2))
        self.unc_head = nn.Conv2d(c, 1, 3, padding=1)
        self.pos = nn.Parameter(torch.zeros(1, cfg.bev_cells * cfg.bev_cells, c))

    @property
    def cell_m(self) -> float:
        """Metres per overhead / satellite feature cell."""
        return self.config.sat_m_per_px * STRIDE

    def bev_grid(self, K: torch.Tensor, height_m: torch.Tensor,  # noqa: N803
                 img_hw) -> torch.Tensor:
        """Return the sampling grid (B, n, n, 2) of the ground feature map for each overhead cell.

        Overhead cells are in the camera's heading frame (forward = up), camera at the centre.
        Invisible cells get coordinates outside [-1, 1] (zero features).
        """
        n = self.config.bev_cells
        ax = (torch.arange(n, dtype=K.dtype, device=K.device) - (n - 1) / 2) * self.cell_m
        fwd = -ax[:, None].expand(n, n)
        right = ax[None, :].expand(n, n)
        z = fwd[None]
        x = right[None]
        y = height_m[:, None, None].expand(-1, n, n)
        zs = torch.where(z > 0.5, z, torch.full_like(z, float('nan')))
        u = K[:, 0, 0, None, None] * x / zs + K[:, 0, 2, None, None]
        v = K[:, 1, 1, None, None] * y / zs + K[:, 1, 2, None, None]
        h, w = img_hw
        gx = 2 * (u + 0.5) / w - 1
        gy = 2 * (v + 0.5) / h - 1
        grid = torch.stack([gx, gy], -1)
        return torch.nan_to_num(grid, nan=-2.0)

    def forward(self, ground: torch.Tensor, sat: torch.Tensor, K: torch.Tensor,  # noqa: N803
                height_m: torch.Tensor, yaw_prior: torch.Tensor) -> Dict[str, torch.Tensor]:
        """Run the model.

        ground (B,3,Hg,Wg), sat (B,3,S,S) north-up centred on the prior position, K (B,3,3)
        of the ground input, height_m (B,), yaw_prior (B,) ENU rad. Returns 'yaw' (B,),
        'logits' (B,S/4,S/4) over camera positions, 'xy' (B,2) soft-argmax offset in metres
        (east, north) from the crop centre, 'rot_vec' (B,2).
        """
        cfg = self.config
        fg = self.ground_enc(ground)
        fs = self.sat_enc(sat)
        b, c = fg.shape[:2]
        grid = self.bev_grid(K, height_m, ground.shape[-2:])
        bev = F.grid_sample(fg, grid, align_corners=False, padding_mode='zeros')
        n = cfg.bev_cells
        tokens = bev.flatten(2).transpose(1, 2) + self.pos
        tokens = self.norm1(tokens + self.self_attn(tokens, tokens, tokens)[0])
        kv = F.adaptive_avg_pool2d(fg, (4, 8)).flatten(2).transpose(1, 2)
        tokens = self.norm2(tokens + self.cross_attn(tokens, kv, kv)[0])
        bev = tokens.transpose(1, 2).reshape(b, c, n, n)
        bev_prior = _rotate(bev, yaw_prior - math.pi / 2)
        sat_c = F.interpolate(fs, size=(n, n), mode='bilinear', align_corners=False) \
            if fs.shape[-1] != n else fs
        rv = self.rot_head(torch.cat([bev_prior, sat_c], 1))
        dyaw = torch.atan2(rv[:, 1], rv[:, 0] + 1.0)
        yaw = yaw_prior + dyaw
        templ = _rotate(bev, yaw - math.pi / 2)
        templ = F.normalize(templ, dim=1)
        fsn = F.normalize(fs, dim=1)
        hs, ws = fs.shape[-2:]
        corr = F.conv2d(fsn.reshape(1, b * c, hs, ws), templ, groups=b, padding=n // 2)
        corr = corr.reshape(b, corr.shape[-2], corr.shape[-1])[:, :hs, :ws]
        corr = corr / float(n * n)  # mean cosine similarity, in [-1, 1]
        logits = corr * cfg.correlation_scale + self.unc_head(fs)[:, 0]
        prob = logits.flatten(1).softmax(-1).reshape(b, hs, ws)
        ys = ((hs - 1) / 2 - torch.arange(hs, dtype=prob.dtype)) * self.cell_m
        xs = (torch.arange(ws, dtype=prob.dtype) - (ws - 1) / 2) * self.cell_m
        x = (prob.sum(1) * xs).sum(-1)
        y = (prob.sum(2) * ys).sum(-1)
        return {'yaw': yaw, 'logits': logits, 'prob': prob, 'xy': torch.stack([x, y], -1),
                'rot_vec': rv}


def _rotate(feat: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate feature maps counter-clockwise (as seen north-up) by ``angle`` rad."""
    c, s = torch.cos(angle), torch.sin(angle)
    # Output pixel (x right, y down) samples input at R(-angle) in image axes.
    theta = torch.stack([torch.stack([c, -s, torch.zeros_like(c)], -1),
                         torch.stack([s, c, torch.zeros_like(c)], -1)], 1)
    grid = F.affine_grid(theta, list(feat.shape), align_corners=False)
    return F.grid_sample(feat, grid, align_corners=False, padding_mode='zeros')


def loss_fn(out: Dict[str, torch.Tensor], yaw_gt: torch.Tensor, xy_gt: torch.Tensor,
            cell_m: float) -> torch.Tensor:
    """Yaw (1 - cos) + position cross-entropy on the true cell + soft-argmax L1 (cells)."""
    logits = out['logits']
    b, hs, ws = logits.shape
    col = (xy_gt[:, 0] / cell_m + (ws - 1) / 2).round().long().clamp(0, ws - 1)
    row = ((hs - 1) / 2 - xy_gt[:, 1] / cell_m).round().long().clamp(0, hs - 1)
    ce = F.cross_entropy(logits.flatten(1), row * ws + col)
    l_yaw = (1 - torch.cos(out['yaw'] - yaw_gt)).mean()
    l_xy = (out['xy'] - xy_gt).abs().sum(-1).mean() / cell_m
    return l_yaw + ce + 0.1 * l_xy


def save_checkpoint(model: CrossViewNet, path: Path | str, extra: Optional[dict] = None) -> None:
    """Write weights and config to a .pt file."""
    torch.save({'config': dataclasses.asdict(model.config), 'state_dict': model.state_dict(),
                'extra': dict(extra or {})}, str(path))


def load_checkpoint(path: Path | str) -> CrossViewNet:
    """Load a model written by :func:`save_checkpoint` (CPU, eval mode)."""
    p = Path(path)
    if not p.is_file():
        raise CrossViewError(f'cross-view checkpoint not found: {p}')
    ck = torch.load(str(p), map_location='cpu', weights_only=True)
    cfg = LearnedConfig(**{**ck['config'], 'checkpoint_path': str(p)})
    model = CrossViewNet(cfg)
    model.load_state_dict(ck['state_dict'])
    model.eval()
    return model


def prepare_inputs(image: np.ndarray, intr: Intrinsics, tile: Tile, center_xy_m,
                   cfg: LearnedConfig):
    """Resize the ground image (and K) and resample the tile to the network's satellite crop."""
    h, w = image.shape[:2]
    gw = cfg.ground_size_px
    gh = max(8, int(round(h * gw / w / 4)) * 4)
    sx, sy = gw / w, gh / h
    g = cv2.resize(image, (gw, gh), interpolation=cv2.INTER_AREA)
    k = np.array([[intr.fx_px * sx, 0, (intr.cx_px + 0.5) * sx - 0.5],
                  [0, intr.fy_px * sy, (intr.cy_px + 0.5) * sy - 0.5], [0, 0, 1]])
    s = cfg.sat_size_px
    r = cfg.sat_m_per_px / tile.m_per_px
    c = tile.enu_to_px(np.asarray(center_xy_m, float)[:2])
    # Network px (i, j) -> tile px: c + r * ((j, i) - (s - 1) / 2)
    a = np.array([[r, 0, c[0] - r * (s - 1) / 2], [0, r, c[1] - r * (s - 1) / 2]])
    sat = cv2.warpAffine(tile.image, a, (s, s), flags=cv2.INTER_AREA | cv2.WARP_INVERSE_MAP)
    return g, k, sat


def to_tensor(img: np.ndarray) -> torch.Tensor:
    """HxWx3 uint8 -> (3,H,W) float in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float() / 255.0


class LearnedEstimator:
    """Estimator wrapping a trained :class:`CrossViewNet` (ground images)."""

    name = NAME

    def __init__(self, config: Optional[LearnedConfig] = None) -> None:
        cfg = config or LearnedConfig()
        if not cfg.checkpoint_path:
            raise CrossViewError("the 'learned' estimator needs LearnedConfig.checkpoint_path "
                                 '(train one with cvdsfm train-crossview)')
        self.model = load_checkpoint(cfg.checkpoint_path)
        # Architecture from the checkpoint, run-time thresholds from the given config.
        self.config = dataclasses.replace(self.model.config, min_confidence=cfg.min_confidence,
                                          camera_height_m=cfg.camera_height_m)

    @torch.no_grad()
    def estimate(self, image, intrinsics, tile: Tile, kind: str = 'ground', gps_xy_m=None,
                 gps_sigma_m=None, heading_rad=None, heading_sigma_rad=None,
                 altitude_m=None, pitch_rad=None, pitch_measured=True) -> CrossViewEstimate:
        """Register a ground image against the tile with the network (the pitch is unused)."""
        cfg = self.config
        h, w = image.shape[:2]
        intr = intrinsics or Intrinsics.default_for(w, h)
        center = gps_xy_m if gps_xy_m is not None else tile.center_enu_m
        g, k, sat = prepare_inputs(image, intr, tile, center, cfg)
        yaw0 = float(heading_rad) if heading_rad is not None else math.pi / 2
        out = self.model(to_tensor(g)[None], to_tensor(sat)[None],
                         torch.from_numpy(k).float()[None],
                         torch.tensor([float(altitude_m or cfg.camera_height_m)]),
                         torch.tensor([yaw0]))
        prob = out['prob'][0].numpy().astype(float)
        hs, ws = prob.shape
        cell = self.model.cell_m
        ys = ((hs - 1) / 2 - np.arange(hs)) * cell
        xs = (np.arange(ws) - (ws - 1) / 2) * cell
        xx, yy = np.meshgrid(xs, ys)
        mx, my = float((prob * xx).sum()), float((prob * yy).sum())
        cxx = float((prob * (xx - mx) ** 2).sum()) + cell ** 2 / 12
        cyy = float((prob * (yy - my) ** 2).sum()) + cell ** 2 / 12
        cxy = float((prob * (xx - mx) * (yy - my)).sum())
        i, j = np.unravel_index(int(prob.argmax()), prob.shape)
        near = (np.abs(np.arange(hs)[:, None] - i) <= 1) & (np.abs(np.arange(ws)[None] - j) <= 1)
        peak = float(prob[near].sum())
        rv = out['rot_vec'][0].numpy()
        rlen = float(np.hypot(rv[0] + 1.0, rv[1]))
        var_yaw = 0.05 ** 2 + 1.0 / (1.0 + 10 * rlen)
        if peak < cfg.min_confidence:
            return CrossViewEstimate.invalid(f'position probability peak {peak:.2f} < '
                                             f'{cfg.min_confidence}', NAME)
        cov = np.array([[cxx, cxy, 0], [cxy, cyy, 0], [0, 0, var_yaw]])
        return CrossViewEstimate(valid=True, x_m=float(center[0]) + mx,
                                 y_m=float(center[1]) + my,
                                 yaw_rad=wrap_angle(float(out['yaw'][0])), covariance=cov,
                                 confidence=peak, estimator=NAME)
