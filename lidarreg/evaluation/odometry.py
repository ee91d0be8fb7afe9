"""Trajectory metrics (the KITTI odometry devkit) and the odometry runner.

**The KITTI metric** (:func:`kitti_odometry_error`, a port of ``evaluate_odometry.cpp`` of
the KITTI odometry devkit): for every first frame ``0, 10, 20, ...`` (``step`` frames
apart) and every length ``L`` of 100, 200, ..., 800 m, the last frame is the first one
whose distance along the **ground-truth** path exceeds the first frame's by more than
``L``; segments that run past the end are skipped. With the relative motions
``dG = inv(G_first) G_last`` and ``dE = inv(E_first) E_last`` and the error
``X = inv(dE) dG``, a segment's errors are ``|t(X)| / L`` and
``arccos(clip((tr R(X) - 1) / 2, -1, 1)) / L``. Over all segments (every length
pooled, as the devkit and the KITTI leaderboard):

* ``t_rel`` = 100 x mean translational error, in **%**;
* ``r_rel`` = mean rotational error in **degrees per 100 m** (rad/m x 180/pi x 100).

Both are invariant to a rigid transform applied to a whole trajectory (only relative
motions enter), so an estimate need not start at the identity nor share the ground
truth's world frame. The errors are computed in whatever frame both trajectories use;
KITTI's ground-truth files are camera-0 poses, so estimates of a LiDAR method must be
converted (:func:`lidar_to_camera_poses`, what ``lidarreg odometry`` writes).

(KISS-ICP's ``kiss_icp.metrics.sequence_error`` ports the same code but returns
float32, rotations in deg/m, and converts with 180/3.14: ``r_rel = 100 * r_kiss * 3.14 / pi``.)

**Files** (:func:`evaluate_trajectory_files`): KITTI pose files of 12 columns, or 13 with a
frame index first. A 13-column estimate (e.g. one that skips the first frames) is aligned
to the ground truth **by frame index**: the ground-truth rows of the estimate's frames are
taken, and the metric is computed on those aligned pairs of poses (segments start every
``step`` aligned rows, distances run along the ground truth restricted to those frames;
for an estimate missing only its first frames this is the devkit on the remaining frames).
A frame of the estimate beyond the ground truth is an error. Two 12-column files of
different lengths cannot be aligned: a ``ValueError`` gives both lengths.

**Odometry** (:func:`run_odometry`): consecutive scans registered and chained,
``P_0 = I``, ``P_i = P_{i-1} T_{i -> i-1}``, with any method of the harness
(:class:`PairwiseOdometry`; methods that use an initial guess get the constant-velocity
prediction ``T_{i-1 -> i-2}``), or KISS-ICP's own map-based pipeline
(:class:`KissICPOdometry`).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "KITTI_LENGTHS",
    "KissICPOdometry",
    "OdometryResult",
    "PairwiseOdometry",
    "SegmentErrors",
    "absolute_trajectory_error",
    "align_by_frames",
    "camera_to_lidar_poses",
    "evaluate_trajectory_files",
    "kitti_odometry_error",
    "kitti_segment_errors",
    "lidar_to_camera_poses",
    "load_trajectory_pair",
    "run_odometry",
    "scale_aligned",
    "trajectory_distances",
    "umeyama_alignment",
]

#: the segment lengths of the KITTI devkit (m)
KITTI_LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


def _poses(name: str, P: Any) -> np.ndarray:
    a = np.asarray(P, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"{name}: expected (N, 4, 4) or (N, 3, 4) poses, got shape {a.shape}")
    if a.shape[1] == 3:
        full = np.zeros((len(a), 4, 4))
        full[:, :3] = a
        full[:, 3, 3] = 1.0
        a = full
    if not np.all(np.isfinite(a)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(a.reshape(len(a), -1)), axis=1))[0])
        raise ValueError(f"{name}: pose {bad} is not finite")
    return a


# ----------------------------------------------------------------------------- the devkit metric
def trajectory_distances(poses: Any) -> np.ndarray:
    """(N,) cumulative path length (m) along the positions ``P[:3, 3]`` (0 at the first pose)."""
    P = _poses("poses", poses)
    if len(P) == 0:
        return np.zeros(0)
    step = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(step)])


@dataclass(frozen=True)
class SegmentErrors:
    """Per-segment errors of the KITTI metric (one entry per evaluated segment).

    Attributes:
        first_frame, last_frame: (S,) int64 indices into the (aligned) trajectories.
        length: (S,) segment lengths (m): 100 .. 800.
        t_err: (S,) translational error per metre (m/m).
        r_err: (S,) rotational error per metre (rad/m).
        speed: (S,) ``length / (0.1 (last - first + 1))`` m/s, as the devkit (10 Hz).
    """

    first_frame: np.ndarray
    last_frame: np.ndarray
    length: np.ndarray
    t_err: np.ndarray
    r_err: np.ndarray
    speed: np.ndarray

    def __len__(self) -> int:
        return int(self.length.size)


def kitti_segment_errors(
    gt: Any, est: Any, *, lengths: Sequence[float] = KITTI_LENGTHS, step: int = 10
) -> SegmentErrors:
    """The segment errors of the KITTI devkit (``calcSequenceErrors``).

    Args:
        gt: (N, 4, 4) (or (N, 3, 4)) ground-truth poses.
        est: (N, 4, 4) estimated poses, row ``i`` the same frame as ``gt[i]``.
        lengths: segment lengths (m), the devkit's 100 .. 800.
        step: frames between first frames (10: one second at 10 Hz).

    Returns:
        :class:`SegmentErrors`, ordered by first frame then length (the devkit's order).
    """
    G = _poses("gt", gt)
    E = _poses("est", est)
    if len(G) != len(E):
        raise ValueError(f"gt and est must have one pose per frame: gt has {len(G)} poses, est has {len(E)}")
    if int(step) < 1:
        raise ValueError(f"step: expected >= 1, got {step}")
    L = np.asarray(lengths, dtype=np.float64)
    if L.ndim != 1 or not np.all(L > 0):
        raise ValueError(f"lengths: expected positive lengths, got {lengths!r}")
    n = len(G)
    dist = trajectory_distances(G)
    first = np.arange(0, n, int(step))
    # last frame: the first i with dist[i] > dist[first] + len (dist is non-decreasing)
    ff, ll = np.meshgrid(first, L, indexing="ij")
    ff, ll = ff.ravel(), ll.ravel()
    last = np.searchsorted(dist, dist[ff] + ll, side="right") if n else np.zeros(0, np.int64)
    ok = last < n
    ff, ll, last = ff[ok], ll[ok], last[ok].astype(np.int64)
    if ff.size == 0:
        z = np.zeros(0)
        return SegmentErrors(z.astype(np.int64), z.astype(np.int64), z, z, z, z)
    # the devkit inverts with a general 4x4 inverse (Eigen's .inverse()); so do we
    dG = np.linalg.inv(G[ff]) @ G[last]
    dE = np.linalg.inv(E[ff]) @ E[last]
    X = np.linalg.inv(dE) @ dG
    t_err = np.linalg.norm(X[:, :3, 3], axis=1)
    cos = 0.5 * (X[:, 0, 0] + X[:, 1, 1] + X[:, 2, 2] - 1.0)
    r_err = np.arccos(np.clip(cos, -1.0, 1.0))
    speed = ll / (0.1 * (last - ff + 1))
    return SegmentErrors(ff.astype(np.int64), last, ll, t_err / ll, r_err / ll, speed)


@dataclass(frozen=True)
class OdometryResult:
    """The KITTI odometry metric of one trajectory.

    Attributes:
        t_rel: mean translational error over all segments, % (NaN without segments).
        r_rel: mean rotational error over all segments, degrees per 100 m.
        segments: number of segments evaluated (all lengths).
        frames: poses evaluated (after alignment).
        per_length: ``{length (m): {"t_rel": %, "r_rel": deg/100 m, "segments": n}}``.
        length_m: ground-truth path length (m) of the evaluated frames.
        ate: RMSE (m) of the positions after a rigid (no scale) alignment of the estimate
            onto the ground truth (:func:`absolute_trajectory_error`).
        missing_frames: ground-truth frames without an estimate (13-column estimates).
        scale: the factor applied to the estimate's translations (1 unless ``align="scale"``).
    """

    t_rel: float
    r_rel: float
    segments: int
    frames: int
    per_length: dict[float, dict[str, float]] = field(default_factory=dict)
    length_m: float = float("nan")
    ate: float = float("nan")
    missing_frames: int = 0
    scale: float = 1.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (NaN -> None; per-length keys are the lengths as strings, e.g. ``"100"``)."""

        def clean(v: Any) -> Any:
            if isinstance(v, float) and math.isnan(v):
                return None
            if isinstance(v, dict):
                return {(f"{k:g}" if isinstance(k, float) else str(k)): clean(x) for k, x in v.items()}
            return v

        return clean(asdict(self))

    def format(self) -> str:
        """Human-readable lines."""
        if self.segments == 0:
            head = (f"no KITTI segment: the trajectory is {self.length_m:.1f} m long, shorter than "
                    f"the shortest segment length (t_rel and r_rel undefined)")
        else:
            head = f"t_rel: {self.t_rel:.4f} %   r_rel: {self.r_rel:.4f} deg/100 m   ({self.segments} segments)"
        lines = [head, f"frames: {self.frames} ({self.missing_frames} ground-truth frames without estimate), "
                       f"path {self.length_m:.1f} m, ATE {self.ate:.3f} m"
                       + (f", estimate scaled by {self.scale:.4f}" if self.scale != 1.0 else "")]
        for L, row in self.per_length.items():
            if row["segments"]:
                lines.append(f"  {L:5.0f} m: t_rel {row['t_rel']:.4f} %  r_rel {row['r_rel']:.4f} deg/100 m  "
                             f"({row['segments']} segments)")
        return "\n".join(lines)


def umeyama_alignment(source: Any, target: Any, *, with_scale: bool = False) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares ``(s, R, t)`` with ``target ~ s R source + t`` (Umeyama 1991).

    Args:
        source, target: (N, 3) corresponding points.
        with_scale: also estimate the scale ``s`` (else ``s = 1``: a rigid alignment).

    Returns:
        ``(s, R (3, 3), t (3,))``.
    """
    X = np.asarray(source, dtype=np.float64).reshape(-1, 3)
    Y = np.asarray(target, dtype=np.float64).reshape(-1, 3)
    if len(X) != len(Y) or len(X) == 0:
        raise ValueError(f"source and target: expected the same non-zero number of points, got {len(X)} and {len(Y)}")
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    U, S, Vt = np.linalg.svd(Yc.T @ Xc / len(X))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    var = float(np.mean(np.sum(Xc**2, axis=1)))
    s = float(np.trace(np.diag(S) @ D) / var) if with_scale and var > 0 else 1.0
    return s, R, my - s * R @ mx


def absolute_trajectory_error(gt: Any, est: Any) -> float:
    """RMSE (m) of the positions after the rigid (rotation + translation, no scale) Umeyama
    alignment of ``est``'s positions onto ``gt``'s (KISS-ICP's ATE)."""
    G = _poses("gt", gt)[:, :3, 3]
    E = _poses("est", est)[:, :3, 3]
    if len(G) != len(E):
        raise ValueError(f"gt has {len(G)} poses, est has {len(E)}")
    if len(G) == 0:
        return float("nan")
    _, R, t = umeyama_alignment(E, G)
    aligned = E @ R.T + t
    return float(np.sqrt(np.mean(np.sum((aligned - G) ** 2, axis=1))))


def scale_aligned(gt: Any, est: Any) -> tuple[np.ndarray, float]:
    """The estimate with its translations scaled by the Umeyama (sim(3)) scale onto ``gt``'s positions.

    For monocular estimates, whose scale is arbitrary (``kitti-odom-eval --align 7dof``); the
    rotation and translation of the alignment are not applied, since ``t_rel`` and ``r_rel``
    do not depend on them. Returns ``(scaled est, scale)``.
    """
    G = _poses("gt", gt)
    E = _poses("est", est).copy()
    s, _, _ = umeyama_alignment(E[:, :3, 3], G[:, :3, 3], with_scale=True)
    E[:, :3, 3] *= s
    return E, s


def kitti_odometry_error(
    gt: Any, est: Any, *, lengths: Sequence[float] = KITTI_LENGTHS, step: int = 10, missing_frames: int = 0,
    align: str = "none",
) -> OdometryResult:
    """The KITTI devkit metric of two aligned trajectories (one pose per frame in each).

    Args:
        gt: (N, 4, 4) ground truth.
        est: (N, 4, 4) estimate (any world frame: only relative motions enter).
        lengths: segment lengths (m), 100 .. 800.
        step: frames between segment starts, 10.
        missing_frames: reported as is (see :func:`evaluate_trajectory_files`).
        align: ``"none"`` (the devkit) or ``"scale"``: first scale the estimate's
            translations by :func:`scale_aligned` (monocular methods).

    Returns:
        :class:`OdometryResult` (``t_rel`` %, ``r_rel`` degrees / 100 m).
    """
    if align not in ("none", "scale"):
        raise ValueError(f"align: expected 'none' or 'scale', got {align!r}")
    scale = 1.0
    if align == "scale":
        est, scale = scale_aligned(gt, est)
    seg = kitti_segment_errors(gt, est, lengths=lengths, step=step)
    k = 180.0 / math.pi * 100.0
    per: dict[float, dict[str, float]] = {}
    for L in lengths:
        sel = seg.length == float(L)
        n = int(sel.sum())
        per[float(L)] = {
            "t_rel": float(seg.t_err[sel].mean() * 100.0) if n else float("nan"),
            "r_rel": float(seg.r_err[sel].mean() * k) if n else float("nan"),
            "segments": n,
        }
    n = len(seg)
    dist = trajectory_distances(gt)
    return OdometryResult(
        t_rel=float(seg.t_err.mean() * 100.0) if n else float("nan"),
        r_rel=float(seg.r_err.mean() * k) if n else float("nan"),
        segments=n,
        frames=int(len(dist)),
        per_length=per,
        length_m=float(dist[-1]) if len(dist) else 0.0,
        ate=absolute_trajectory_error(gt, est),
        missing_frames=int(missing_frames),
        scale=scale,
    )


# ------------------------------------------------------------------------------------ files
def align_by_frames(
    gt: np.ndarray, gt_frames: np.ndarray | None, est: np.ndarray, est_frames: np.ndarray | None,
    *, gt_name: str = "gt", est_name: str = "est",
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Pair the rows of two trajectories by frame index.

    ``*_frames`` is the frame index of every row (the 13-column variant) or ``None`` for a
    12-column file (rows are frames ``0 .. N-1``). If neither has frame indices the lengths
    must be equal.

    Returns:
        ``(gt (M, 4, 4), est (M, 4, 4), frames (M,), missing)``: the estimate's frames in its
        order, and how many ground-truth frames have no estimate.

    Raises:
        ValueError: 12-column files of different lengths (both lengths named); an estimated
            frame without a ground-truth pose; no common frame.
    """
    if gt_frames is None and est_frames is None:
        if len(gt) != len(est):
            raise ValueError(
                f"{gt_name} has {len(gt)} poses but {est_name} has {len(est)}: with 12 columns the rows are "
                "frames 0 .. N-1 and must match one to one; write the estimate with 13 columns "
                "(frame index first) to evaluate a subset of the frames"
            )
        return gt, est, np.arange(len(gt), dtype=np.int64), 0
    gf = np.arange(len(gt), dtype=np.int64) if gt_frames is None else np.asarray(gt_frames, dtype=np.int64)
    ef = np.arange(len(est), dtype=np.int64) if est_frames is None else np.asarray(est_frames, dtype=np.int64)
    pos = {int(f): i for i, f in enumerate(gf)}
    missing = [int(f) for f in ef if int(f) not in pos]
    if missing:
        raise ValueError(
            f"{est_name} has poses for frame(s) {missing[:5]}{' ...' if len(missing) > 5 else ''} "
            f"({len(missing)} in all) that {gt_name} does not have ({gt_name} frames {int(gf.min()) if gf.size else '-'}"
            f" .. {int(gf.max()) if gf.size else '-'}, {len(gf)} poses)"
        )
    if ef.size == 0:
        raise ValueError(f"{est_name} has no poses")
    idx = np.array([pos[int(f)] for f in ef], dtype=np.int64)
    return gt[idx], est, ef, int(len(gf) - len(ef))


def load_trajectory_pair(
    gt_path: str | os.PathLike[str], est_path: str | os.PathLike[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Read two KITTI pose files (12 or 13 columns) and align them (:func:`align_by_frames`).

    Raises:
        FileNotFoundError: a missing file.
        ValueError: a malformed row (the file and line are named: wrong number of columns,
            non-numbers), or trajectories that cannot be aligned.
    """
    from ..data.datasets.poses import read_kitti_pose_file

    gt, gf = read_kitti_pose_file(gt_path)
    est, ef = read_kitti_pose_file(est_path)
    if len(gt) == 0:
        raise ValueError(f"{os.fspath(gt_path)}: no poses")
    if len(est) == 0:
        raise ValueError(f"{os.fspath(est_path)}: no poses")
    return align_by_frames(gt, gf, est, ef, gt_name=os.fspath(gt_path), est_name=os.fspath(est_path))


def evaluate_trajectory_files(
    gt_path: str | os.PathLike[str], est_path: str | os.PathLike[str], *,
    lengths: Sequence[float] = KITTI_LENGTHS, step: int = 10, align: str = "none",
) -> OdometryResult:
    """The KITTI metric of an estimated pose file against a ground-truth one (see the module docstring)."""
    gt, est, _, missing = load_trajectory_pair(gt_path, est_path)
    return kitti_odometry_error(gt, est, lengths=lengths, step=step, missing_frames=missing, align=align)


# ----------------------------------------------------------------------------------- frames
def lidar_to_camera_poses(poses: Any, Tr: Any) -> np.ndarray:
    """LiDAR poses -> camera-0 poses as in KITTI's files: ``P_cam = Tr P_lidar Tr^-1``.

    ``Tr`` is calib.txt's velodyne -> camera-0 transform (``p_cam = Tr p_velo``); the first
    pose stays the identity when it is one.
    """
    P = _poses("poses", poses)
    T = np.asarray(Tr, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"Tr: expected a (4, 4) matrix, got shape {T.shape}")
    return T @ P @ np.linalg.inv(T)


def camera_to_lidar_poses(poses: Any, Tr: Any) -> np.ndarray:
    """Inverse of :func:`lidar_to_camera_poses`: ``P_lidar = Tr^-1 P_cam Tr``."""
    P = _poses("poses", poses)
    T = np.asarray(Tr, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"Tr: expected a (4, 4) matrix, got shape {T.shape}")
    return np.linalg.inv(T) @ P @ T


# --------------------------------------------------------------------------------- odometry
def _method_name(method: Any) -> str:
    return str(getattr(method, "name", None) or getattr(method, "__name__", None) or type(method).__name__)


class PairwiseOdometry:
    """Odometry by chaining a pairwise method: ``P_i = P_{i-1} method(scan_i, scan_{i-1}, init)``.

    Args:
        method: any harness method (``method(source, target, init=None) -> (4, 4)``).
        constant_velocity: give the method the previous relative motion as its initial
            guess; ``None`` (default): when the method says it uses one (``uses_init``,
            the ICP baselines), not for learned models, which regress the full motion.

    Every step's pose comes with its confidence (:func:`lidarreg.evaluation.baselines.estimate`):
    ``confidences`` and ``accepted`` hold one entry per scan (the first scan's: 1.0, True).
    """

    def __init__(self, method: Any, *, constant_velocity: bool | None = None) -> None:
        self.method = method
        self.name = _method_name(method)
        self.constant_velocity = bool(getattr(method, "uses_init", False)) if constant_velocity is None else constant_velocity
        self.reset()

    def reset(self) -> None:
        self.pose = np.eye(4)
        self._last = None
        self._delta = np.eye(4)
        self.confidences: list[float] = []
        self.accepted: list[bool] = []

    def step(self, points: np.ndarray) -> np.ndarray:
        """Add the next scan; returns its (4, 4) pose in the frame of the first scan."""
        from .baselines import estimate

        if self._last is not None:
            init = self._delta if self.constant_velocity else None
            e = estimate(self.method, points, self._last, init)
            T = np.asarray(e.transform, dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise RuntimeError(f"{self.name} returned a non-finite or mis-shaped transform {T.shape}")
            self._delta = T
            self.pose = self.pose @ T
            self.confidences.append(float(e.confidence))
            self.accepted.append(bool(e.accepted))
        else:
            self.confidences.append(1.0)
            self.accepted.append(True)
        self._last = points
        return self.pose.copy()


class KissICPOdometry:
    """KISS-ICP's own odometry pipeline (``kiss_icp.kiss_icp.KissICP``): registration against
    the local voxel map, adaptive threshold and constant-velocity prediction.

    Configuration: KISS-ICP's defaults (max range 100 m, voxel 1 m, 20 points per voxel),
    no deskewing (KITTI odometry scans are already motion-compensated and carry no per-point
    times), 1 thread. Needs the optional ``kiss-icp`` package. ``confidences`` / ``accepted``:
    of each scan's motion from the previous scan
    (:func:`lidarreg.evaluation.baselines.score_pose`; the first scan's: 1.0, True).
    """

    name = "kiss-icp"

    def __init__(self, *, max_range: float = 100.0, min_range: float = 0.0, voxel: float | None = None,
                 num_threads: int = 1) -> None:
        from .baselines import import_kiss_icp, kiss_config

        import_kiss_icp()
        self._config = kiss_config(max_range, min_range, voxel, num_threads=num_threads)
        self.reset()

    def reset(self) -> None:
        from kiss_icp.kiss_icp import KissICP

        self._pipeline = KissICP(self._config)
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self.confidences: list[float] = []
        self.accepted: list[bool] = []

    def step(self, points: np.ndarray) -> np.ndarray:
        from .baselines import score_pose, xyz64

        self._pipeline.register_frame(xyz64("points", points), np.zeros(0))
        pose = np.array(self._pipeline.last_pose, dtype=np.float64)
        if self._last is None:
            self.confidences.append(1.0)
            self.accepted.append(True)
        else:
            e = score_pose(points, self._last[0], np.linalg.inv(self._last[1]) @ pose)
            self.confidences.append(e.confidence)
            self.accepted.append(e.accepted)
        self._last = (points, pose)
        return pose


def run_odometry(
    scans: Iterable[np.ndarray], odometry: Any, *, total: int | None = None, progress: bool = False,
    desc: str = "odometry",
) -> tuple[np.ndarray, np.ndarray]:
    """Run an odometry (:class:`PairwiseOdometry`, :class:`KissICPOdometry`, or a harness
    method, which is wrapped in :class:`PairwiseOdometry`) over scans in order.

    Args:
        scans: (N_i, 3+) point arrays, or :class:`lidarreg.data.datasets.Scan` objects.
        odometry: see above.
        total: number of scans (for the progress bar).
        progress: show a tqdm bar (on stderr).

    Returns:
        ``(poses (N, 4, 4), seconds (N,))``: LiDAR poses in the frame of the first scan
        (``poses[0] = I``) and the time spent in each step (reading excluded).
    """
    if not hasattr(odometry, "step"):
        odometry = PairwiseOdometry(odometry)
    from tqdm import tqdm

    poses, secs = [], []
    for item in tqdm(scans, total=total, desc=desc, unit="scan", disable=not progress):
        pts = item.points if hasattr(item, "points") else item
        t0 = time.perf_counter()
        poses.append(odometry.step(pts))
        secs.append(time.perf_counter() - t0)
    return np.array(poses).reshape(-1, 4, 4), np.array(secs)
