"""The one store of the landmark <-> keypoint relation (COLMAP's observation manager).

Two indexes of one relation, changed only here: per landmark the images that observe it and
their keypoints (``tracks_of``), per image the landmark of each keypoint or -1 (``lm_of``).
The reprojection factors of the graph are made from these observations (see
:meth:`MapState.observe`); after the graph dropped factors or variables,
:meth:`Observations.retire_missing` takes back what it no longer holds.

A localized image (a revisit) observes nothing, but keeps a keypoint -> landmark lookup for
the next pass (:meth:`set_lookup`): that one is one-sided by design, and its landmarks may
retire under it (:meth:`live`).
"""

from __future__ import annotations

from typing import Callable, Dict, Iterable, List, Optional, Set, Tuple

import numpy as np


class Observations:
    """Landmark id -> {image index: keypoint}, and image index -> landmark per keypoint."""

    def __init__(self) -> None:
        """Create an empty store."""
        self.tracks_of: Dict[int, Dict[int, int]] = {}
        self.lm_of: Dict[int, np.ndarray] = {}
        self.next_lm = 0

    # ---- images and landmarks
    def add_image(self, idx: int, num_keypoints: int) -> None:
        """Create an image's keypoint -> landmark table (all -1)."""
        self.lm_of[idx] = np.full(num_keypoints, -1, dtype=np.int64)

    def new_landmark(self) -> int:
        """Create a landmark without observations; returns its id."""
        lm = self.next_lm
        self.next_lm += 1
        self.tracks_of[lm] = {}
        return lm

    def has(self, lm: int) -> bool:
        """Whether a landmark is active."""
        return lm in self.tracks_of

    def __len__(self) -> int:
        """Return the number of active landmarks."""
        return len(self.tracks_of)

    def track(self, lm: int) -> Dict[int, int]:
        """Return {image index: keypoint} of a landmark (empty for an unknown one)."""
        return self.tracks_of.get(lm, {})

    def track_length(self, lm: int) -> int:
        """Return the number of images observing a landmark."""
        return len(self.tracks_of.get(lm, ()))

    def landmarks_of(self, idx: int, keypoints: Optional[np.ndarray] = None) -> np.ndarray:
        """Landmark (or -1) of an image's keypoints (all of them by default)."""
        t = self.lm_of[idx]
        return t if keypoints is None else t[keypoints]

    def live(self, lms: np.ndarray) -> np.ndarray:
        """Mask of the ids in ``lms`` that are active landmarks."""
        return np.fromiter((int(j) in self.tracks_of for j in lms), bool, len(lms))

    # ---- changes
    def observe(self, lm: int, idx: int, kp: int) -> None:
        """Record that image idx's keypoint kp sees landmark lm."""
        self.tracks_of[lm][idx] = int(kp)
        self.lm_of[idx][kp] = lm

    def unobserve(self, lm: int, idx: int) -> None:
        """Remove image idx's observation of landmark lm (if any)."""
        kp = self.tracks_of.get(lm, {}).pop(idx, None)
        if kp is not None and self.lm_of[idx][kp] == lm:
            self.lm_of[idx][kp] = -1

    def unobserve_image(self, idx: int) -> None:
        """Remove every observation of one image."""
        for lm in [lm for lm, track in self.tracks_of.items() if idx in track]:
            self.unobserve(lm, idx)

    def retire(self, lm: int) -> None:
        """Remove a landmark and all of its observations."""
        for i in list(self.tracks_of.get(lm, ())):
            self.unobserve(lm, i)
        self.tracks_of.pop(lm, None)

    def retire_missing(self, in_graph: Callable[[int], bool],
                       kept: Optional[Set[Tuple[int, int]]] = None) -> None:
        """Retire landmarks the graph no longer has; with ``kept`` also lone observations.

        ``kept``: the (landmark, image) pairs of the graph's projection factors.
        """
        for lm in list(self.tracks_of):
            if not in_graph(lm):
                self.retire(lm)
            elif kept is not None:
                for i in [i for i in self.tracks_of[lm] if (lm, i) not in kept]:
                    self.unobserve(lm, i)

    def set_lookup(self, idx: int, keypoints: np.ndarray, lms: np.ndarray) -> None:
        """Set a localized image's table: inlier keypoints -> landmarks, no observation."""
        t = self.lm_of[idx]
        t[:] = -1
        t[keypoints] = lms

    def drop_table(self, idx: int) -> None:
        """Forget an image's table (an image that keeps its pose only)."""
        self.lm_of[idx] = np.full(0, -1, dtype=np.int64)

    # ---- checks
    def violations(self, lookups: Iterable[int] = ()) -> List[str]:
        """Where the two indexes disagree (empty when consistent); ``lookups``: localized."""
        out = []
        lookups = set(lookups)
        for lm, track in self.tracks_of.items():
            for i, kp in track.items():
                if not (0 <= kp < len(self.lm_of[i])) or self.lm_of[i][kp] != lm:
                    out.append(f'landmark {lm}: image {i} keypoint {kp} not in its table')
        for i, t in self.lm_of.items():
            for kp in np.flatnonzero(t >= 0):
                lm = int(t[kp])
                if i in lookups:
                    continue
                if self.tracks_of.get(lm, {}).get(i) != kp:
                    out.append(f'image {i} keypoint {kp}: landmark {lm} does not list it')
        return out
