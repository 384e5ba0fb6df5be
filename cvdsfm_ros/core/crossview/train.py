"""Training of the learned cross-view model on synthetic worlds (ground image / satellite pairs).

A sample is (ground image, satellite crop centred on the noisy GPS position, K, camera
height, heading prior, true yaw, true offset of the camera from the crop centre in metres).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, List, Optional, Sequence

import cv2
import numpy as np
import torch
from tqdm import tqdm

from cvdsfm_ros.core.crossview.config import LearnedConfig
from cvdsfm_ros.core.crossview.learned import (CrossViewNet, loss_fn, prepare_inputs,
                                               save_checkpoint, to_tensor)
from cvdsfm_ros.core.crossview.types import CrossViewError
from cvdsfm_ros.core.types import GROUND, yaw_of_rotation

LOG = logging.getLogger(__name__)


@dataclass
class Sample:
    """One training pair as tensors."""

    ground: torch.Tensor
    sat: torch.Tensor
    K: torch.Tensor  # noqa: N815
    height_m: float
    yaw_prior: float
    yaw_gt: float
    xy_gt: torch.Tensor


def samples_from_world(world_dir: Path | str, cfg: LearnedConfig,
                       max_samples: Optional[int] = None) -> List[Sample]:
    """Ground-image samples of one synthetic world (``cvdsfm synth`` layout)."""
    from cvdsfm_ros.core.dataset_io import load_dataset
    from cvdsfm_ros.core.tiles import GeoRaster

    ds = load_dataset(world_dir)
    sat_path = ds.ortho_path or Path(world_dir) / 'satellite.tif'
    if not Path(sat_path).is_file():
        raise CrossViewError(f'{world_dir}: no satellite raster ({sat_path})')
    raster = GeoRaster(sat_path, ds.frame)
    out: List[Sample] = []
    span_m = cfg.sat_size_px * cfg.sat_m_per_px
    for f in ds.frames:
        if f.kind != GROUND or f.T_map_cam is None or f.intrinsics is None:
            continue
        center = f.gps_enu_m[:2] if f.gps_enu_m is not None else f.gt_enu_m[:2]
        img = cv2.imread(str(ds.image_path(f)), cv2.IMREAD_COLOR)
        if img is None:
            LOG.warning('cannot read %s', ds.image_path(f))
            continue
        tile = raster.crop(center, (int(span_m / raster.m_per_px) + 8,) * 2)
        g, k, sat = prepare_inputs(img[..., ::-1], f.intrinsics, tile, center, cfg)
        yaw = yaw_of_rotation(f.T_map_cam[:3, :3])
        prior = f.heading_rad if f.heading_rad is not None else yaw
        height = f.gt_enu_m[2] - float(getattr(ds, 'ground_height_m', 0.0) or 0.0)
        out.append(Sample(to_tensor(g), to_tensor(sat), torch.from_numpy(k).float(),
                          float(height), float(prior), float(yaw),
                          torch.tensor(f.gt_enu_m[:2] - np.asarray(center), dtype=torch.float32)))
        if max_samples and len(out) >= max_samples:
            break
    raster.close()
    return out


def collate(batch: Sequence[Sample]):
    """Stack samples into batched tensors."""
    return (torch.stack([s.ground for s in batch]), torch.stack([s.sat for s in batch]),
            torch.stack([s.K for s in batch]), torch.tensor([s.height_m for s in batch]),
            torch.tensor([s.yaw_prior for s in batch]), torch.tensor([s.yaw_gt for s in batch]),
            torch.stack([s.xy_gt for s in batch]))


def train(model: CrossViewNet, samples: Sequence[Sample], epochs: int = 1,
          steps: Optional[int] = None, progress: bool = True) -> List[float]:
    """Train with Adam; returns the loss of every step."""
    cfg = model.config
    if not samples:
        raise CrossViewError('no training samples (worlds without ground images?)')
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    model.train()
    losses: List[float] = []
    bs = min(cfg.batch_size, len(samples))
    per_epoch = max(1, math.ceil(len(samples) / bs))
    total = steps if steps is not None else epochs * per_epoch
    bar = tqdm(range(total), disable=not progress, desc='train-crossview')
    for _ in bar:
        idx = rng.choice(len(samples), size=bs, replace=False)
        g, s, k, h, yp, yg, xy = collate([samples[i] for i in idx])
        out = model(g, s, k, h, yp)
        loss = loss_fn(out, yg, xy, model.cell_m)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        bar.set_postfix(loss=f'{losses[-1]:.3f}')
    model.eval()
    return losses


def train_on_worlds(world_dirs: Iterable[Path | str], out_path: Path | str, epochs: int = 5,
                    config: Optional[LearnedConfig] = None, progress: bool = True) -> List[float]:
    """Load every world's ground samples, train a fresh model and save the checkpoint."""
    cfg = config or LearnedConfig()
    samples: List[Sample] = []
    for w in world_dirs:
        samples += samples_from_world(w, cfg)
    LOG.info('training on %d ground samples', len(samples))
    model = CrossViewNet(cfg)
    losses = train(model, samples, epochs=epochs, progress=progress)
    save_checkpoint(model, out_path, {'losses': losses, 'worlds': [str(w) for w in world_dirs]})
    return losses
