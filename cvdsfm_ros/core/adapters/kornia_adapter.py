"""Everything this package calls in kornia (0.9.x): model construction, weights, inference.

Models are built with kornia's classes and loaded from verified local files
(:mod:`cvdsfm_ros.core.features.weights`); when no local file exists and downloads are allowed,
kornia's own ``from_pretrained`` / ``LightGlue(features)`` download path is used.
"""

from __future__ import annotations

import logging
from typing import Callable, Dict, Optional, Tuple

import numpy as np
import torch

from cvdsfm_ros.core.features import weights as W
from cvdsfm_ros.core.features.types import WeightsError

LOG = logging.getLogger(__name__)

# LightGlue feature type -> weights name in weights.WEIGHTS
LIGHTGLUE_WEIGHTS = {'disk': 'disk-lightglue', 'aliked': 'aliked-lightglue',
                     'xfeat': 'xfeat-lighterglue'}


def _load(path) -> Dict[str, torch.Tensor]:
    """Load a checkpoint on CPU, tensors only."""
    return torch.load(str(path), map_location='cpu', weights_only=True)


def _local_or_download(name: str, weights_dir: Optional[str], allow_download: bool,
                       load_local: Callable, download: Callable):
    """Build from the verified local file, else through kornia's download if allowed."""
    try:
        path = W.resolve(name, weights_dir)
    except WeightsError as e:
        if not (allow_download and W.is_missing_error(e)):
            raise
        LOG.info('weights %s not found locally, trying kornia download', name)
        try:
            return download()
        except Exception as d:  # noqa: BLE001 - any network / hub failure
            raise WeightsError(f'{e} (download failed: {type(d).__name__}: {d})') from None
    return load_local(path)


def image_tensor(image_rgb8: np.ndarray, device: str) -> torch.Tensor:
    """RGB uint8 (H, W, 3) -> float (1, 3, H, W) in [0, 1]."""
    t = torch.from_numpy(np.ascontiguousarray(image_rgb8)).permute(2, 0, 1)[None]
    return t.to(device=device, dtype=torch.float32) / 255.0


def load_disk(weights_dir: Optional[str], allow_download: bool, device: str) -> torch.nn.Module:
    """Return kornia's DISK with the 'depth' checkpoint, in eval mode."""
    from kornia.feature import DISK

    def local(path):
        model = DISK()
        model.load_state_dict(_load(path)['extractor'])
        return model

    model = _local_or_download('disk-depth', weights_dir, allow_download, local,
                               lambda: DISK.from_pretrained('depth'))
    return model.to(device).eval()


def run_disk(model: torch.nn.Module, image: torch.Tensor, max_keypoints: int,
             nms_window_px: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Detect with DISK (padded to multiples of 16); keypoints in network pixels."""
    with torch.inference_mode():
        f = model(image, n=max_keypoints, window_size=nms_window_px,
                  pad_if_not_divisible=True)[0]
    return (f.keypoints.float().cpu().numpy(), f.detection_scores.float().cpu().numpy(),
            f.descriptors.float().cpu().numpy())


def load_aliked(model_name: str, max_keypoints: int, detection_threshold: float,
                weights_dir: Optional[str], allow_download: bool, device: str) -> torch.nn.Module:
    """Return kornia's ALIKED ``model_name`` with its checkpoint, in eval mode."""
    from kornia.feature import ALIKED
    kwargs = dict(model_name=model_name, max_num_keypoints=max_keypoints,
                  detection_threshold=detection_threshold)

    def local(path):
        model = ALIKED(**kwargs)
        model.load_state_dict(_load(path))
        return model

    model = _local_or_download(model_name, weights_dir, allow_download, local,
                               lambda: ALIKED.from_pretrained(**kwargs))
    return model.to(device).eval()


def run_aliked(model: torch.nn.Module,
               image: torch.Tensor) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Detect with ALIKED; keypoints in network pixels."""
    with torch.inference_mode():
        f = model(image)[0]
    return (f.keypoints.float().cpu().numpy(), f.keypoint_scores.float().cpu().numpy(),
            f.descriptors.float().cpu().numpy())


def load_xfeat(max_keypoints: int, weights_dir: Optional[str], allow_download: bool,
               device: str) -> torch.nn.Module:
    """Return kornia's XFeat with its checkpoint, in eval mode."""
    from kornia.feature import XFeat

    def local(path):
        model = XFeat(top_k=max_keypoints)
        model.net.load_state_dict(_load(path))
        return model

    model = _local_or_download('xfeat', weights_dir, allow_download, local,
                               lambda: XFeat.from_pretrained(top_k=max_keypoints))
    return model.to(device).eval()


def run_xfeat(model: torch.nn.Module, image: torch.Tensor,
              max_keypoints: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Detect with XFeat; keypoints in network pixels."""
    with torch.inference_mode():
        f = model.detectAndCompute(image, top_k=max_keypoints)[0]
    return (f['keypoints'].float().cpu().numpy(), f['scores'].float().cpu().numpy(),
            f['descriptors'].float().cpu().numpy())


def _rename_lightglue_keys(sd: Dict[str, torch.Tensor], n_layers: int) -> Dict[str, torch.Tensor]:
    """Map the released checkpoints' key names onto kornia's module names."""
    out = {}
    for k, v in sd.items():
        if k.startswith('matcher.'):
            k = k[len('matcher.'):]
        for i in range(n_layers):
            k = k.replace(f'self_attn.{i}.', f'transformers.{i}.self_attn.')
            k = k.replace(f'cross_attn.{i}.', f'transformers.{i}.cross_attn.')
        out[k] = v
    return out


def load_lightglue(features: str, filter_threshold: float, depth_confidence: float,
                   width_confidence: float, weights_dir: Optional[str], allow_download: bool,
                   device: str) -> torch.nn.Module:
    """Return kornia's LightGlue for ``features`` ('disk', 'aliked', 'xfeat'), in eval mode."""
    from kornia.feature import LightGlue
    if features not in LIGHTGLUE_WEIGHTS:
        raise WeightsError(
            f'no LightGlue weights for {features!r}; known: {list(LIGHTGLUE_WEIGHTS)}')
    conf = {k: v for k, v in LightGlue.features[features].items() if k != 'weights'}
    conf.update(filter_threshold=filter_threshold)
    if features != 'xfeat':  # LighterGlue was trained with its own pruning settings
        conf.update(depth_confidence=depth_confidence, width_confidence=width_confidence)

    def local(path):
        model = LightGlue(features=None, **conf)
        sd = _rename_lightglue_keys(_load(path), model.conf.n_layers)
        missing = model.load_state_dict(sd, strict=False).missing_keys
        params = dict(model.named_parameters())
        bad = [k for k in missing if k in params]
        if bad:
            raise WeightsError(f'weights file {path} lacks LightGlue parameters {bad[:3]}...')
        return model

    model = _local_or_download(LIGHTGLUE_WEIGHTS[features], weights_dir, allow_download, local,
                               lambda: LightGlue(features, **conf))
    return model.to(device).eval()


def run_lightglue(model: torch.nn.Module, kpts_a: np.ndarray, desc_a: np.ndarray,
                  size_a: Tuple[int, int], kpts_b: np.ndarray, desc_b: np.ndarray,
                  size_b: Tuple[int, int], device: str) -> Tuple[np.ndarray, np.ndarray]:
    """Match two keypoint sets; ``size_*`` is (w, h) of the frame the keypoints are in."""
    def tensor(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x, np.float32))[None].to(device)

    def side(k, d, s):
        return {'keypoints': tensor(k), 'descriptors': tensor(d),
                'image_size': torch.tensor([list(s)], dtype=torch.float32, device=device)}
    with torch.inference_mode():
        out = model({'image0': side(kpts_a, desc_a, size_a),
                     'image1': side(kpts_b, desc_b, size_b)})
    return (out['matches'][0].cpu().numpy().astype(np.int64),
            out['scores'][0].float().cpu().numpy())
