"""The one image path of the offline run and the feature_matcher node: pairs, matches, checks.

A new image becomes a :class:`FrontImage` (its features, calibration, coarse position and
viewing direction, and its bird's-eye view where its attitude and height are known);
:meth:`FrontEnd.match` selects its candidate pairs among earlier images, matches them on the
images (and on the bird's-eye views where one camera is oblique) and verifies each pair's
matches by its two-view geometry. ``cvdsfm run`` and the node both call it with the same
:class:`~cvdsfm_ros.core.features.config.PairConfig`, so the same settings give the same pairs
and matches whichever way an image arrives.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Hashable, List, Optional, Sequence, Tuple

import numpy as np

from cvdsfm_ros.core.features import ground_plane as gp
from cvdsfm_ros.core.features.config import FeatureConfig, PairConfig
from cvdsfm_ros.core.features.pairs import PairCandidate, select_pairs
from cvdsfm_ros.core.features.types import Features, Matches


@dataclass(frozen=True)
class Attitude:
    """A camera's tilt to gravity and height above the ground under it (gimbal / IMU)."""

    elevation_deg: float  # of the optical axis: 0 level, -90 nadir
    roll_deg: float
    height_m: float


@dataclass
class FrontImage:
    """What the front end keeps of an image for its later pairs."""

    image_id: Hashable
    vehicle: str
    kind: str
    features: Features
    K: Optional[np.ndarray]  # noqa: N815
    position_m: Optional[np.ndarray]
    view_direction: Optional[np.ndarray]
    ground: Optional[gp.GroundView] = None
    elevation_deg: Optional[float] = None

    @property
    def num_own(self) -> int:
        """Return how many keypoints are the image's own (the bird's-eye view's follow)."""
        return len(self.features)

    @property
    def keypoints(self) -> np.ndarray:
        """Return the keypoints the mapper gets: the image's, then its view's, image pixels."""
        own = np.asarray(self.features.keypoints, float).reshape(-1, 2)
        if self.ground is None:
            return own
        return np.vstack([own, self.ground.keypoints_in_image()])


@dataclass(frozen=True)
class PairMatches:
    """Verified matches of a new image with an earlier one (indices into ``keypoints``)."""

    other: Hashable
    matches: Matches
    verification: Any  # features.verify.Verification


def view_direction(kind: str, heading_rad: Optional[float]) -> Optional[np.ndarray]:
    """Return a rough optical axis in ENU from the kind and a heading, for pair selection."""
    if heading_rad is None:
        return None
    horizontal = np.array([np.cos(heading_rad), np.sin(heading_rad), 0.0])
    if kind == 'aerial':  # mostly downwards: the horizontal part matters less
        return 0.4 * horizontal + np.array([0.0, 0.0, -1.0])
    return horizontal


class FrontEnd:
    """Features, bird's-eye views, pair selection, matching and verification."""

    def __init__(self, pipeline: Any, pair_config: Optional[PairConfig] = None,
                 feature_config: Optional[FeatureConfig] = None) -> None:
        """Use ``pipeline`` (features.get_pipeline) for the images themselves."""
        from cvdsfm_ros.core.features import get_pipeline
        self.pipeline = pipeline
        self.cfg = pair_config or PairConfig()
        self.ground_pipe = None
        if self.cfg.ground_plane_gsd_m > 0:
            self.ground_pipe = get_pipeline('sift+nn', feature_config or FeatureConfig())

    def image(self, image_id: Hashable, vehicle: str, kind: str, image: Optional[np.ndarray],
              K: Optional[np.ndarray], position_m: Optional[np.ndarray],  # noqa: N803
              heading_rad: Optional[float], attitude: Optional[Attitude] = None,
              features: Optional[Features] = None) -> FrontImage:
        """Extract (unless ``features`` are given) and build the bird's-eye view if it can."""
        feats = features if features is not None else self.pipeline.extract(image)
        view = None
        if self.ground_pipe is not None and image is not None and attitude is not None \
                and attitude.height_m > 0:
            K_view = K  # noqa: N806
            if K_view is None:  # the mapper's f_init (verification keeps K unknown)
                from cvdsfm_ros.core.types import Intrinsics
                K_view = Intrinsics.default_for(image.shape[1], image.shape[0]).K  # noqa: N806
            cam = gp.camera_from_attitude(K_view, attitude.elevation_deg, attitude.roll_deg,
                                          attitude.height_m)
            far = self.cfg.ground_plane_aerial_far_m if kind == 'aerial' else \
                self.cfg.ground_plane_far_m
            view = gp.ground_view(self.ground_pipe, image, cam, self.cfg.ground_plane_gsd_m,
                                  (self.cfg.ground_plane_near_m, far))
        return FrontImage(image_id, vehicle, kind, feats, K, position_m,
                          view_direction(kind, heading_rad), view,
                          None if attitude is None else float(attitude.elevation_deg))

    def pairs(self, new: FrontImage, earlier: Sequence[FrontImage]) -> List[FrontImage]:
        """Return the earlier images to match ``new`` with (see features.pairs)."""
        c = self.cfg
        by_id = {e.image_id: e for e in earlier}
        chosen = select_pairs(PairCandidate(new.image_id, new.position_m, new.view_direction),
                              [PairCandidate(e.image_id, e.position_m, e.view_direction)
                               for e in earlier],
                              k_max=c.k_max, max_distance_m=c.max_distance_m,
                              max_view_angle_deg=c.max_view_angle_deg)
        return [by_id[i] for i in chosen]

    def match(self, new: FrontImage, earlier: Sequence[FrontImage]) -> List[PairMatches]:
        """Match ``new`` with its candidate pairs; the pairs with verified matches."""
        out = []
        for other in self.pairs(new, earlier):
            m, kp_a, kp_b = self._match_pair(other, new)
            if len(m.indices) == 0:
                continue
            v = self.pipeline.verify_points(kp_a, kp_b, m, K_a=other.K, K_b=new.K)
            if v.num_inliers > 0:
                out.append(PairMatches(other.image_id, m, v))
        return out

    def _bird_pair(self, a: FrontImage, b: FrontImage) -> bool:
        """Whether a pair is matched in bird's-eye views too: both have one, one is oblique."""
        if a.ground is None or b.ground is None:
            return False
        highest = max(a.elevation_deg, b.elevation_deg)
        return 90.0 + highest >= self.cfg.ground_plane_min_tilt_deg

    def _match_pair(self, a: FrontImage,
                    b: FrontImage) -> Tuple[Matches, np.ndarray, np.ndarray]:
        m = self.pipeline.match(a.features, b.features)
        if not self._bird_pair(a, b):
            return m, a.features.keypoints, b.features.keypoints
        g = gp.match_rectified(self.ground_pipe, a.ground.features, a.ground.rect,
                               b.ground.features, b.ground.rect)
        idx = g.indices[g.inliers] + np.array([a.num_own, b.num_own])
        if len(idx):
            m = Matches(np.vstack([np.asarray(m.indices, np.int64).reshape(-1, 2), idx]),
                        np.concatenate([np.asarray(m.scores, np.float32),
                                        np.ones(len(idx), np.float32)]))
        return m, a.keypoints, b.keypoints
