"""Feature tracks from pairwise matches (union-find).

A feature is (image index, keypoint index), encoded as one int ``img << 24 | kp``. Tracks are
the connected components of the match graph. A component holding two different keypoints of
one image (a wrong match joined two tracks) or longer than ``max_len`` is *inconsistent*; for
those the mapper falls back to the direct matches of a feature.
"""

from __future__ import annotations

from typing import Dict, List, Tuple

import numpy as np

_SHIFT = 24
_MASK = (1 << _SHIFT) - 1


def feat(img: int, kp: int) -> int:
    """Encode a feature."""
    return (int(img) << _SHIFT) | int(kp)


def unfeat(f: int) -> Tuple[int, int]:
    """Decode a feature into (image index, keypoint index)."""
    return f >> _SHIFT, f & _MASK


class Tracks:
    """Union-find over features plus the pairwise matches."""

    def __init__(self) -> None:
        """Create empty tables."""
        self.parent: Dict[int, int] = {}
        self.members: Dict[int, List[int]] = {}
        self.pairs: Dict[Tuple[int, int], np.ndarray] = {}  # (a, b), a < b -> (M, 2)
        self.neighbors: Dict[int, Dict[int, int]] = {}  # img -> {other: num matches}
        self._removed_since_rebuild = 0

    def add_image(self, img: int) -> None:
        """Make an image known (no matches yet)."""
        self.neighbors.setdefault(img, {})

    def find(self, f: int) -> int:
        """Root of a feature's component (path halving)."""
        p = self.parent
        if f not in p:
            return f
        while p[f] != f:
            p[f] = p[p[f]]
            f = p[f]
        return f

    def _union(self, a: int, b: int) -> None:
        for f in (a, b):
            if f not in self.parent:
                self.parent[f] = f
                self.members[f] = [f]
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return
        if len(self.members[ra]) < len(self.members[rb]):
            ra, rb = rb, ra
        self.parent[rb] = ra
        self.members[ra].extend(self.members.pop(rb))

    def add_matches(self, a: int, b: int, idx: np.ndarray) -> None:
        """Store inlier matches (M, 2) between images a and b and join their tracks."""
        if a > b:
            a, b, idx = b, a, idx[:, ::-1]
        idx = np.asarray(idx, dtype=np.int64).reshape(-1, 2)
        key = (a, b)
        if key in self.pairs:
            idx = np.unique(np.concatenate([self.pairs[key], idx]), axis=0)
        self.pairs[key] = idx
        self.neighbors.setdefault(a, {})[b] = len(idx)
        self.neighbors.setdefault(b, {})[a] = len(idx)
        for qa, qb in idx:
            self._union(feat(a, qa), feat(b, qb))

    def remove_image(self, img: int) -> None:
        """Forget an image's matches (its features leave the tracks).

        The union-find is rebuilt from the remaining matches once the removed images reach
        a quarter of those with matches (amortized: its size stays bounded by the live ones).
        """
        for other in self.neighbors.pop(img, {}):
            self.pairs.pop((min(img, other), max(img, other)), None)
            self.neighbors.get(other, {}).pop(img, None)
        self.neighbors[img] = {}
        self._removed_since_rebuild += 1
        live = sum(1 for v in self.neighbors.values() if v)
        if self._removed_since_rebuild >= max(16, live // 4):
            self._rebuild_components()

    def _rebuild_components(self) -> None:
        self.parent, self.members = {}, {}
        for (a, b), idx in self.pairs.items():
            for qa, qb in idx:
                self._union(feat(a, qa), feat(b, qb))
        self._removed_since_rebuild = 0

    def matches(self, a: int, b: int) -> np.ndarray:
        """Return the pair's matches, shape (M, 2), oriented from a to b."""
        if a < b:
            return self.pairs.get((a, b), np.zeros((0, 2), np.int64))
        m = self.pairs.get((b, a))
        return np.zeros((0, 2), np.int64) if m is None else m[:, ::-1]

    def num_matches(self, a: int, b: int) -> int:
        """Return the number of inlier matches between two images."""
        return self.neighbors.get(a, {}).get(b, 0)

    def component(self, f: int, max_len: int) -> Dict[int, int] | None:
        """Consistent track of a feature as {img: kp}, or None when inconsistent."""
        r = self.find(f)
        mem = self.members.get(r, [f])
        if len(mem) > max_len:
            return None
        out: Dict[int, int] = {}
        for g in mem:
            img, kp = unfeat(g)
            if out.get(img, kp) != kp:
                return None
            out[img] = kp
        return out

    def direct(self, img: int, kp: int, allowed) -> Dict[int, int]:
        """Direct matches of one feature in images of ``allowed`` as {img: kp}."""
        out = {img: kp}
        for other in self.neighbors.get(img, {}):
            if other not in allowed:
                continue
            m = self.matches(img, other)
            hit = m[m[:, 0] == kp]
            if len(hit):
                out[other] = int(hit[0, 1])
        return out


def triangulate(Ps: np.ndarray, uv: np.ndarray) -> np.ndarray:  # noqa: N803
    """Multi-view DLT of one point: Ps (n, 3, 4) pixel projection matrices, uv (n, 2)."""
    A = np.concatenate([uv[:, 0:1] * Ps[:, 2] - Ps[:, 0], uv[:, 1:2] * Ps[:, 2] - Ps[:, 1]])
    _, _, vt = np.linalg.svd(A)
    X = vt[-1]
    if abs(X[3]) < 1e-12:
        return np.full(3, np.nan)
    return X[:3] / X[3]


def project(P: np.ndarray, X: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:  # noqa: N803
    """Project points X (n, 3) with P (3, 4): (uv (n, 2), depth (n,))."""
    x = X @ P[:, :3].T + P[:, 3]
    z = x[:, 2]
    with np.errstate(divide='ignore', invalid='ignore'):
        return x[:, :2] / z[:, None], z


def projection_matrix(K: np.ndarray, T_map_cam: np.ndarray) -> np.ndarray:  # noqa: N803
    """3x4 pixel projection matrix of a camera pose."""
    R, t = T_map_cam[:3, :3], T_map_cam[:3, 3]
    return K @ np.hstack([R.T, (-R.T @ t)[:, None]])


def max_ray_angle_deg(centers: np.ndarray, X: np.ndarray) -> float:  # noqa: N803
    """Largest angle between the rays from camera centres (n, 3) to point X."""
    d = X[None, :] - centers
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    c = np.clip(d @ d.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(c.min())))
