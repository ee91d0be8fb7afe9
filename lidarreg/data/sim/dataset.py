"""Simulated training pairs in memory, and KITTI-format sequences on disk.

On disk a sequence has the flat layout read by ``lidarreg.data.datasets.KITTIOdometry``::

    DIR/velodyne/000000.bin ...   float32 x, y, z, intensity (KITTI .bin)
    DIR/poses.txt                 one row per frame: the 3x4 camera-0 pose, row-major, 12 numbers
    DIR/calib.txt                 P0..P3 and Tr (velodyne -> camera 0), as KITTI's sequence 00
    DIR/times.txt                 seconds, one row per frame

``poses.txt`` holds camera poses as KITTI's ground truth does: with ``Tr`` the
velodyne-to-camera transform and ``P_lidar`` the pose of a frame in the lidar frame of
frame 0, ``P_cam = Tr @ P_lidar @ inv(Tr)``; read back with ``P_lidar = inv(Tr) @ P_cam @ Tr``
(:func:`camera_to_lidar_poses`; ``lidarreg.data.datasets.KITTIOdometry(DIR)`` does this on reading).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from ...geometry import as_transforms
from ..io import write_points
from ._random import TAG, rng
from .lidar import LidarModel
from .simulator import Simulator
from .world import WorldConfig

__all__ = [
    "KITTI_P",
    "KITTI_TR",
    "SimulatedPairs",
    "cached_scan",
    "camera_to_lidar_poses",
    "collate_pairs",
    "lidar_to_camera_poses",
    "write_kitti_sequence",
]

#: KITTI's velodyne -> camera-0 transform (odometry sequences 00-02), 4x4
KITTI_TR: np.ndarray = np.array([
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
    [0.0, 0.0, 0.0, 1.0],
])
KITTI_TR.flags.writeable = False

#: KITTI's camera projection matrices P0..P3 (sequences 00-02), 3x4 each
KITTI_P: dict[str, np.ndarray] = {
    name: np.array([[7.188560e02, 0.0, 6.071928e02, tx], [0.0, 7.188560e02, 1.852157e02, ty], [0.0, 0.0, 1.0, tz]])
    for name, (tx, ty, tz) in {
        "P0": (0.0, 0.0, 0.0),
        "P1": (-3.861448e02, 0.0, 0.0),
        "P2": (4.538225e01, -1.130887e-01, 3.779761e-03),
        "P3": (-3.372877e02, 2.369057e00, 4.915215e-03),
    }.items()
}


def lidar_to_camera_poses(poses, Tr=KITTI_TR) -> np.ndarray:
    """``Tr @ P @ inv(Tr)`` for every (4, 4) lidar pose (KITTI's ground-truth convention)."""
    p, Tr = as_transforms(poses, "poses"), np.asarray(Tr, dtype=np.float64)
    return Tr @ p @ np.linalg.inv(Tr)


def camera_to_lidar_poses(poses, Tr=KITTI_TR) -> np.ndarray:
    """``inv(Tr) @ P @ Tr``: the inverse of :func:`lidar_to_camera_poses`."""
    p, Tr = as_transforms(poses, "poses"), np.asarray(Tr, dtype=np.float64)
    return np.linalg.inv(Tr) @ p @ Tr


def _row(m: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(m, dtype=np.float64)[:3].reshape(-1))


def write_kitti_sequence(out: str | os.PathLike, frames: Iterable[tuple[np.ndarray, np.ndarray]],
                         times: Sequence[float] | None = None, Tr=KITTI_TR) -> int:
    """Write ``(points, pose)`` frames as a KITTI sequence (see the module docstring).

    Args:
        out: the sequence folder (created; existing files are overwritten).
        frames: ``(points (N, 4), pose (4, 4))`` pairs; ``pose`` is the lidar pose in any fixed
            frame -- it is re-expressed relative to the first frame, as KITTI's.
        times: seconds per frame (default: 0.1 s apart); ``times.txt`` starts at 0.
        Tr: velodyne -> camera transform written to ``calib.txt`` and used for ``poses.txt``.

    Returns:
        The number of frames written. The bytes depend only on the inputs.
    """
    out = Path(out)
    (out / "velodyne").mkdir(parents=True, exist_ok=True)
    Tr = np.asarray(Tr, dtype=np.float64)
    calib = [f"{k}: {_row(v)}" for k, v in KITTI_P.items()] + [f"Tr: {_row(Tr)}"]
    (out / "calib.txt").write_text("\n".join(calib) + "\n")
    first_inv = None
    rows = []
    n = 0
    for k, (points, pose) in enumerate(frames):
        pose = as_transforms(pose, "pose")[0]
        if first_inv is None:
            first_inv = np.linalg.inv(pose)
        # frame 0 is exactly the identity, as in KITTI's poses
        cam = np.eye(4) if k == 0 else lidar_to_camera_poses(first_inv @ pose, Tr)[0]
        write_points(out / "velodyne" / f"{k:06d}.bin", np.asarray(points, dtype=np.float32)[:, :4])
        rows.append(_row(cam))
        n += 1
    (out / "poses.txt").write_text("\n".join(rows) + ("\n" if rows else ""))
    t = np.arange(n) * 0.1 if times is None else np.asarray(times, dtype=np.float64)[:n]
    t = t - (t[0] if len(t) else 0.0)
    (out / "times.txt").write_text("".join(f"{v:.6e}\n" for v in t))
    return n


# --------------------------------------------------------------------------- pairs
class SimulatedPairs(Dataset):
    """Registration pairs from simulated drives: a map-style torch ``Dataset``.

    Item ``i`` is ``(source, target, T)``: two (N, 4) float32 tensors (x, y, z, intensity in
    their own sensor frames) and the (4, 4) float32 ``T_source_to_target`` that maps source
    points into the target frame (``p_t = R p_s + t``, lidarreg's pose convention). The
    source is frame ``k``, the target frame ``k + gap`` of the same drive
    (:meth:`pair` gives the pair of item ``i`` at any other gap, or reversed).

    Items are deterministic functions of ``(seed, i)``: ``pairs_per_world`` consecutive items
    share a city and a drive (starting ``stride`` frames apart), so workers of a
    ``DataLoader`` can produce any item independently. Simulating an item takes two scans;
    with ``cache_dir`` every simulated scan is kept on disk (about 1.8 MB for HDL-64), so a
    scan simulated once serves every gap and every later run with the same simulator settings.

    Args:
        sensor: preset name or :class:`~lidarreg.data.sim.LidarModel`.
        frame_gap: frames between source and target (10 at 10 Hz: 0-15 m apart, as the
            KITTI registration benchmarks), or ``(lo, hi)`` for a random gap per item.
        seed: dataset seed.
        length: number of items.
        pairs_per_world: items per simulated drive.
        stride: frames between the sources of consecutive items of a drive.
        world_config: city knobs; ``dynamic``: moving cars and pedestrians.
        with_labels: also return the (N,) uint8 semantic labels of both scans (then items
            are ``(source, target, T, source_labels, target_labels)``).
        cache_dir: folder of the scan cache (None: no cache); scans live under a
            sub-folder named by a hash of the settings that define them.
    """

    def __init__(self, sensor: str | LidarModel = "hdl64", frame_gap: int | tuple[int, int] = 10, seed: int = 0,
                 length: int = 1000, pairs_per_world: int = 8, stride: int = 20,
                 world_config: WorldConfig | None = None, dynamic: bool = True, with_labels: bool = False,
                 cache_dir: str | os.PathLike | None = None) -> None:
        gaps = (frame_gap, frame_gap) if isinstance(frame_gap, int) else tuple(frame_gap)
        if len(gaps) != 2 or not all(isinstance(g, int) for g in gaps) or not 1 <= gaps[0] <= gaps[1]:
            raise ValueError(f"frame_gap must be an int >= 1 or a (lo, hi) pair of them, got {frame_gap!r}")
        if length < 1 or pairs_per_world < 1 or stride < 1:
            raise ValueError("length, pairs_per_world and stride must be >= 1")
        self.sensor = sensor
        self.gaps = gaps
        self.seed = int(seed)
        self.length = int(length)
        self.pairs_per_world = int(pairs_per_world)
        self.stride = int(stride)
        self.world_config = world_config
        self.dynamic = dynamic
        self.with_labels = with_labels
        self._sim: Simulator | None = None
        self._sim_index = -1
        self.cache: Path | None = None
        if cache_dir is not None:
            import dataclasses
            import hashlib
            import json

            model = sensor if isinstance(sensor, str) else dataclasses.asdict(sensor)
            key = {"format": "scans-1", "sensor": model, "seed": self.seed, "dynamic": bool(dynamic),
                   "world_config": None if world_config is None else dataclasses.asdict(world_config)}
            text = json.dumps(key, sort_keys=True, default=str)
            self.cache = Path(cache_dir) / hashlib.sha256(text.encode()).hexdigest()[:16]
            self.cache.mkdir(parents=True, exist_ok=True)
            card = self.cache / "key.json"
            if not card.exists():
                card.write_text(text + "\n")

    def __len__(self) -> int:
        return self.length

    def _simulator(self, w: int) -> Simulator:
        if self._sim_index != w:
            world_seed = int(rng(self.seed, TAG["pairs"], w).integers(0, 2**62))
            self._sim = Simulator(self.sensor, seed=world_seed, world_config=self.world_config, dynamic=self.dynamic)
            self._sim_index = w
        return self._sim

    def frames(self, i: int) -> tuple[int, int, int]:
        """(world index, source frame, target frame) of item ``i``."""
        if not 0 <= i < self.length:
            raise IndexError(f"item {i} out of range for {self.length} pairs")
        w, j = divmod(i, self.pairs_per_world)
        g = rng(self.seed, TAG["pairs"], w, j)
        gap = int(g.integers(self.gaps[0], self.gaps[1] + 1))
        src = j * self.stride + int(g.integers(0, self.stride))
        return w, src, src + gap

    def scan(self, w: int, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``(points (N, 4) float32, world pose (4, 4) float64, labels (N,) uint8 or None)`` of frame
        ``frame`` of drive ``w`` (from the cache when there; labels only when ``with_labels``)."""
        def simulate():
            sim = self._simulator(int(w))
            # one trajectory per drive, long enough for every gap (prefixes of a drive agree)
            traj = sim.trajectory(max(int(frame) + 1, (self.pairs_per_world + 1) * self.stride + 64))
            return sim.scan(int(frame), traj)

        path = None if self.cache is None else self.cache / f"w{int(w):07d}_f{int(frame):05d}.npz"
        points, pose, labels = cached_scan(path, simulate)
        return points, pose, (labels if self.with_labels else None)

    def pair(self, i: int, gap: int | None = None, *, reverse: bool = False):
        """Item ``i`` with another frame gap (None: the item's own) and/or reversed (source and
        target swapped, ``T`` inverted): ``(source, target, T)`` as the items (plus labels)."""
        w, a, b = self.frames(int(i))
        if gap is not None:
            if isinstance(gap, bool) or not isinstance(gap, (int, np.integer)) or gap < 1:
                raise ValueError(f"gap must be an int >= 1, got {gap!r}")
            b = a + int(gap)
        if reverse:
            a, b = b, a
        (ps, Ps, ls), (pt, Pt, lt) = self.scan(w, a), self.scan(w, b)
        T = np.linalg.inv(Pt) @ Ps
        out = (torch.from_numpy(np.ascontiguousarray(ps)), torch.from_numpy(np.ascontiguousarray(pt)),
               torch.from_numpy(T.astype(np.float32)))
        if self.with_labels:
            out += (torch.from_numpy(ls), torch.from_numpy(lt))
        return out

    def __getitem__(self, i: int):
        return self.pair(int(i))


def cached_scan(path: Path | None, simulate) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(points, pose, labels)`` of a scan from its cache file ``path`` (``.npz``), or from
    ``simulate()`` (a :class:`~lidarreg.data.sim.SimulatedScan`), then written to ``path`` atomically
    (a temporary file renamed). ``path=None``: no cache. A damaged file is simulated again."""
    if path is not None and path.exists():
        try:
            with np.load(path) as f:
                return f["points"], f["pose"], f["labels"]
        except (OSError, ValueError, KeyError):
            pass
    scan = simulate()
    if path is not None:
        import tempfile

        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=".tmp.npz")
        os.close(fd)
        try:
            np.savez(tmp, points=scan.points, pose=scan.pose, labels=scan.labels)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    return scan.points, scan.pose, scan.labels


def collate_pairs(batch):
    """Collate ragged pairs: lists of source / target clouds and a (B, 4, 4) stack of transforms."""
    src = [b[0] for b in batch]
    tgt = [b[1] for b in batch]
    T = torch.stack([b[2] for b in batch])
    out = (src, tgt, T)
    if len(batch[0]) > 3:
        out += ([b[3] for b in batch], [b[4] for b in batch])
    return out

