"""Read and write estimated camera poses: poses.csv, TUM, COLMAP models and MCAP recordings.

Every reader returns a list of :class:`PoseEstimate`, the one record type ``cvdsfm eval``
scores. Positions are camera centres in the map frame (ENU at the datum) or, for a COLMAP
model that was never georeferenced, in the model's own frame (the evaluation's similarity
alignment takes care of that). ``R_map_cam`` rotates camera optical coordinates into the map.
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Iterable, List, Optional, Sequence

import numpy as np

from cvdsfm_ros.core.rotations import matrix_from_quat, quat_from_matrix

logger = logging.getLogger(__name__)

MODES = ('registered', 'localized', 'prior_only', 'gps')
CSV_COLUMNS = ('name', 'kind', 'vehicle', 'stamp_ns', 'x_m', 'y_m', 'z_m', 'qw', 'qx', 'qy',
               'qz', 'mode', 'cov_xx', 'cov_xy', 'cov_yy', 'cov_zz', 'cov_yaw')
CAMERA_POSE_TYPE = 'cvdsfm_ros/msg/CameraPose'
POSE_COV_TYPE = 'geometry_msgs/msg/PoseWithCovarianceStamped'
# CameraPose.kind / .mode constants (msg/CrossViewPrior.msg, msg/CameraPose.msg).
MSG_KINDS = {0: 'ground', 1: 'aerial'}
MSG_MODES = {0: 'registered', 1: 'prior_only', 2: 'localized'}


class PosesError(ValueError):
    """A pose file is missing, of an unknown format or malformed."""


@dataclass
class PoseEstimate:
    """One estimated camera pose; unknown fields are '' (strings) or None."""

    name: str
    kind: str
    vehicle: str
    stamp_ns: int
    position_m: np.ndarray
    R_map_cam: Optional[np.ndarray] = None  # noqa: N815 - frames in the name
    mode: str = 'registered'
    cov_xyz: Optional[np.ndarray] = None
    var_yaw_rad2: Optional[float] = None


# ---------------------------------------------------------------------------------------------
# Rotations (Hamilton quaternions, w first)

def quat_to_rot(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    """Return the rotation matrix of a (not necessarily unit) Hamilton quaternion."""
    return matrix_from_quat((qw, qx, qy, qz))


rot_to_quat = quat_from_matrix  # (w, x, y, z), w >= 0


# ---------------------------------------------------------------------------------------------
# poses.csv

def _fmt(v: Optional[float]) -> str:
    return '' if v is None or not np.isfinite(v) else repr(float(v))


def write_poses_csv(estimates: Iterable[PoseEstimate], path: Path) -> None:
    """Write estimates in the project's poses.csv format."""
    path = Path(path)
    with path.open('w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for est in estimates:
            q = ([''] * 4 if est.R_map_cam is None
                 else [_fmt(v) for v in rot_to_quat(est.R_map_cam)])
            c = est.cov_xyz
            cov = [''] * 4 if c is None else [_fmt(c[0, 0]), _fmt(c[0, 1]), _fmt(c[1, 1]),
                                              _fmt(c[2, 2])]
            p = np.asarray(est.position_m, float)
            w.writerow([est.name, est.kind, est.vehicle, int(est.stamp_ns),
                        _fmt(p[0]), _fmt(p[1]), _fmt(p[2]), *q, est.mode, *cov,
                        _fmt(est.var_yaw_rad2)])


def _opt_float(row: dict, key: str) -> Optional[float]:
    v = (row.get(key) or '').strip()
    return float(v) if v else None


def read_poses_csv(path: Path) -> List[PoseEstimate]:
    """Read a poses.csv file; raises PosesError naming a missing column or bad row."""
    path = Path(path)
    with path.open(newline='') as fh:
        reader = csv.DictReader(line for line in fh if not line.startswith('#'))
        missing = [c for c in ('name', 'x_m', 'y_m', 'z_m') if c not in (reader.fieldnames or ())]
        if missing:
            raise PosesError(f'{path}: missing column(s) {", ".join(missing)}')
        out = []
        for i, row in enumerate(reader, start=2):
            try:
                pos = np.array([float(row[k]) if row[k] else np.nan
                                for k in ('x_m', 'y_m', 'z_m')])
                quat = [_opt_float(row, k) for k in ('qw', 'qx', 'qy', 'qz')]
                R = quat_to_rot(*quat) if None not in quat else None  # noqa: N806
                cov_vals = [_opt_float(row, k) for k in ('cov_xx', 'cov_xy', 'cov_yy', 'cov_zz')]
                cov = None
                if None not in cov_vals[:3]:
                    xx, xy, yy, zz = cov_vals
                    cov = np.array([[xx, xy, 0.0], [xy, yy, 0.0],
                                    [0.0, 0.0, np.nan if zz is None else zz]])
                stamp = (row.get('stamp_ns') or '').strip()
                out.append(PoseEstimate(
                    name=row['name'], kind=(row.get('kind') or '').strip(),
                    vehicle=(row.get('vehicle') or '').strip(),
                    stamp_ns=int(stamp) if stamp else -1, position_m=pos, R_map_cam=R,
                    mode=(row.get('mode') or '').strip() or 'registered', cov_xyz=cov,
                    var_yaw_rad2=_opt_float(row, 'cov_yaw')))
            except (ValueError, KeyError) as e:
                raise PosesError(f'{path}:{i}: {e}') from None
    return out


# ---------------------------------------------------------------------------------------------
# TUM (stamp_s x y z qx qy qz qw)

def _stamp_text(stamp_ns: int) -> str:
    sec, ns = divmod(int(stamp_ns), 1_000_000_000)
    return f'{sec}.{ns:09d}'


def write_poses_tum(estimates: Iterable[PoseEstimate], path: Path) -> None:
    """Write estimates as a TUM trajectory (identity rotation where it is unknown)."""
    with Path(path).open('w') as fh:
        for est in estimates:
            R = np.eye(3) if est.R_map_cam is None else est.R_map_cam  # noqa: N806
            qw, qx, qy, qz = rot_to_quat(R)
            x, y, z = np.asarray(est.position_m, float)
            values = ' '.join(repr(float(v)) for v in (x, y, z, qx, qy, qz, qw))
            fh.write(f'{_stamp_text(est.stamp_ns)} {values}\n')


def read_poses_tum(path: Path) -> List[PoseEstimate]:
    """Read a TUM trajectory; names are empty (the evaluation matches them by stamp)."""
    out = []
    for i, line in enumerate(Path(path).read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith('#'):
            continue
        parts = line.replace(',', ' ').split()
        if len(parts) != 8:
            raise PosesError(f'{path}:{i}: expected 8 values (stamp x y z qx qy qz qw), '
                             f'got {len(parts)}')
        try:
            stamp_ns = int(Decimal(parts[0]) * 1_000_000_000)
            x, y, z, qx, qy, qz, qw = (float(v) for v in parts[1:])
            R = quat_to_rot(qw, qx, qy, qz)  # noqa: N806
        except (InvalidOperation, ValueError) as e:
            raise PosesError(f'{path}:{i}: {e}') from None
        out.append(PoseEstimate('', '', '', stamp_ns, np.array([x, y, z]), R))
    return out


# ---------------------------------------------------------------------------------------------
# COLMAP model (pycolmap); each API touch is one small function so a version change is local.

def _colmap_reconstruction(path: Path):
    import pycolmap
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as e:  # pycolmap raises plain RuntimeError / ValueError
        raise PosesError(f'{path}: not a readable COLMAP model ({e})') from None


def _colmap_value(obj, attr: str):
    """Return an attribute that some pycolmap versions expose as a method."""
    v = getattr(obj, attr)
    return v() if callable(v) else v


def _colmap_cam_from_world(image) -> Optional[np.ndarray]:
    """3x4 [R|t] of an image, or None when it has no pose."""
    if hasattr(image, 'has_pose') and not _colmap_value(image, 'has_pose'):
        return None
    try:
        rigid = _colmap_value(image, 'cam_from_world')
    except Exception:  # unregistered images raise in some versions
        return None
    return np.asarray(rigid.matrix(), float)


def colmap_mean_reprojection_px(path: Path) -> Optional[float]:
    """Mean reprojection error (px) of a COLMAP model, None when unavailable."""
    try:
        v = float(_colmap_reconstruction(Path(path)).compute_mean_reprojection_error())
    except (PosesError, AttributeError, RuntimeError):
        return None
    return v if np.isfinite(v) and v > 0 else None


def read_colmap(path: Path) -> List[PoseEstimate]:
    """Read the registered images of a COLMAP model folder (cameras/images/points3D)."""
    rec = _colmap_reconstruction(Path(path))
    out = []
    for image in rec.images.values():
        m = _colmap_cam_from_world(image)
        if m is None:
            continue
        R_cam_world, t = m[:, :3], m[:, 3]  # noqa: N806
        centre = -R_cam_world.T @ t
        out.append(PoseEstimate(str(image.name), '', '', -1, centre, R_cam_world.T.copy()))
    return out


def is_colmap_dir(path: Path) -> bool:
    """Whether a folder holds a COLMAP model (binary or text)."""
    return any((Path(path) / f'images{ext}').is_file() and
               (Path(path) / f'cameras{ext}').is_file() for ext in ('.bin', '.txt'))


# ---------------------------------------------------------------------------------------------
# MCAP / rosbag2 recordings of the pose topic

def pose_typestore(msg_dir: Optional[Path] = None):
    """Jazzy typestore with cvdsfm_ros/msg/CameraPose registered from msg/CameraPose.msg."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    if msg_dir is None:
        from cvdsfm_ros.resources import msg_dir as package_msg_dir
        try:
            msg_dir = package_msg_dir()
        except FileNotFoundError as e:
            raise PosesError(str(e)) from None
    candidates = [msg_dir]
    found = [d / 'CameraPose.msg' for d in candidates if (d / 'CameraPose.msg').is_file()]
    if not found:
        raise PosesError(f'CameraPose.msg not found in {", ".join(map(str, candidates))}')
    text = found[0].read_text()
    store.register(get_types_from_msg(text, CAMERA_POSE_TYPE))
    return store


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _from_pose_msg(pose_cov, name: str, kind: str, vehicle: str, stamp_ns: int,
                   mode: str) -> PoseEstimate:
    p, o = pose_cov.pose.position, pose_cov.pose.orientation
    cov6 = np.asarray(pose_cov.covariance, float).reshape(6, 6)
    # unknown: all zeros (common ROS use) or a negative diagonal (sensor_msgs convention)
    known = bool(np.any(cov6 != 0.0) and np.all(np.diag(cov6) >= 0.0))
    try:
        R = quat_to_rot(o.w, o.x, o.y, o.z)  # noqa: N806
    except ValueError:
        R = None  # noqa: N806
    return PoseEstimate(name, kind, vehicle, stamp_ns, np.array([p.x, p.y, p.z], float), R,
                        mode, cov6[:3, :3].copy() if known else None,
                        float(cov6[5, 5]) if known else None)


def _decode(connection_msgtype: str, topic: str, msg) -> PoseEstimate:
    if connection_msgtype == CAMERA_POSE_TYPE:
        return _from_pose_msg(msg.pose, msg.image_id, MSG_KINDS.get(int(msg.kind), ''),
                              msg.vehicle, _stamp_ns(msg.header),
                              MSG_MODES.get(int(msg.mode), 'registered'))
    vehicle = topic.strip('/').split('/')[0] if topic.count('/') > 1 else ''
    return _from_pose_msg(msg.pose, '', '', vehicle, _stamp_ns(msg.header), 'registered')


def _wanted(connections: Sequence, topic: Optional[str]) -> list:
    cams = [c for c in connections if c.msgtype == CAMERA_POSE_TYPE]
    covs = [c for c in connections if c.msgtype == POSE_COV_TYPE]
    chosen = [c for c in connections if c.topic == topic] if topic else (cams or covs)
    if not chosen:
        types = sorted({f'{c.topic} [{c.msgtype}]' for c in connections})
        raise PosesError(f'no {CAMERA_POSE_TYPE} or {POSE_COV_TYPE} topic '
                         f'{"named " + topic + " " if topic else ""}in the recording; '
                         f'it has {", ".join(types) or "no topics"}')
    return chosen


def read_mcap(path: Path, topic: Optional[str] = None) -> List[PoseEstimate]:
    """Read CameraPose (preferred) or PoseWithCovarianceStamped messages from a recording.

    ``path`` is a rosbag2 folder (metadata.yaml, MCAP or sqlite3 storage), an .mcap file inside
    one, or a bare .mcap file without metadata.
    """
    path = Path(path)
    bag_dir = path if path.is_dir() else path.parent
    if (bag_dir / 'metadata.yaml').is_file():
        return _read_rosbag2(bag_dir, topic)
    if path.is_file() and path.suffix == '.mcap':
        return _read_bare_mcap(path, topic)
    raise PosesError(f'{path}: neither a rosbag2 folder nor an .mcap file')


def _read_rosbag2(bag_dir: Path, topic: Optional[str]) -> List[PoseEstimate]:
    from rosbags.highlevel import AnyReader
    store = pose_typestore()
    try:
        with AnyReader([bag_dir], default_typestore=store) as reader:
            conns = _wanted(reader.connections, topic)
            out = []
            for conn, _t, raw in reader.messages(connections=conns):
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                except Exception:  # bag's embedded definition unusable: use ours
                    msg = store.deserialize_cdr(raw, conn.msgtype)
                out.append(_decode(conn.msgtype, conn.topic, msg))
    except PosesError:
        raise
    except Exception as e:
        raise PosesError(f'{bag_dir}: cannot read recording ({e})') from None
    return out


def _read_bare_mcap(path: Path, topic: Optional[str]) -> List[PoseEstimate]:
    from mcap.reader import make_reader
    store = pose_typestore()

    @dataclass
    class _Conn:
        topic: str
        msgtype: str

    try:
        with path.open('rb') as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()
            schemas = summary.schemas if summary else {}
            channels = summary.channels if summary else {}
            conns = {cid: _Conn(ch.topic, schemas[ch.schema_id].name)
                     for cid, ch in channels.items() if ch.schema_id in schemas}
            chosen = {id(c) for c in _wanted(list(conns.values()), topic)}
            out = []
            for _schema, channel, message in reader.iter_messages():
                conn = conns.get(channel.id)
                if conn is None or id(conn) not in chosen:
                    continue
                msg = store.deserialize_cdr(message.data, conn.msgtype)
                out.append(_decode(conn.msgtype, conn.topic, msg))
    except PosesError:
        raise
    except Exception as e:
        raise PosesError(f'{path}: cannot read MCAP file ({e})') from None
    return out


# ---------------------------------------------------------------------------------------------

def read_estimates(path: Path) -> List[PoseEstimate]:
    """Read estimates from poses.csv, .tum/.txt, a COLMAP folder, MCAP/rosbag2 or a run folder."""
    path = Path(path)
    if not path.exists():
        raise PosesError(f'{path}: no such file or folder')
    if path.is_file():
        suffix = path.suffix.lower()
        if suffix == '.csv':
            return read_poses_csv(path)
        if suffix in ('.tum', '.txt'):
            return read_poses_tum(path)
        if suffix in ('.mcap', '.db3') or path.name == 'metadata.yaml':
            return read_mcap(path)
        raise PosesError(f'{path}: unknown pose format {suffix!r} '
                         '(expected .csv, .tum, .mcap, a COLMAP or run folder)')
    if is_colmap_dir(path):
        return read_colmap(path)
    if (path / 'metadata.yaml').is_file():
        return read_mcap(path)
    for pattern in ('poses.csv', 'poses.tum', '*/poses.csv', '*/poses.tum'):
        found = sorted(path.glob(pattern))
        if found:
            return read_estimates(found[0])
    for sub in ('sparse/0', 'sparse', 'colmap', 'model'):
        if is_colmap_dir(path / sub):
            return read_colmap(path / sub)
    mcaps = sorted(path.glob('*.mcap'))
    if mcaps:
        return read_mcap(mcaps[0])
    raise PosesError(f'{path}: no poses.csv, poses.tum, COLMAP model or MCAP recording inside')


def colmap_model_in(path: Path) -> Optional[Path]:
    """Return the COLMAP model folder :func:`read_estimates` would read in ``path``, if any."""
    path = Path(path)
    if not path.is_dir():
        return None
    if is_colmap_dir(path):
        return path
    if any(any(path.glob(p)) for p in ('poses.csv', 'poses.tum', '*/poses.csv', '*/poses.tum')):
        return None
    for sub in ('sparse/0', 'sparse', 'colmap', 'model'):
        if is_colmap_dir(path / sub):
            return path / sub
    return None
