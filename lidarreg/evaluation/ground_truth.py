"""Ground-truth refinement: ICP from an initial (odometry / GPS) pose, as the KITTI benchmarks do.

The published KITTI registration lists (FCGF, DGR, Predator, GeoTransformer,
HRegNet) refine the pose-file relative pose with point-to-point ICP, because
the KITTI ground truth is not accurate enough for the 10 m pairs. FCGF's
``KITTINMPairDataset`` voxelises both scans at 5 cm and runs Open3D
``registration_icp(source, target, 0.2, init, PointToPoint,
max_iteration=200)``; :func:`refine_ground_truth` does the same with
`small_gicp <https://github.com/koide3/small_gicp>`_ (``method="icp"``:
voxel 0.05 m, max correspondence 0.2 m, 200 iterations). ``method="gicp"``
(generalised ICP; defaults voxel 0.25 m, max correspondence 1.0 m) converges
from further away.

Results can be cached on disk (``cache_dir``): one JSON file per call, named
by a SHA-256 of the point arrays' bytes (x, y, z as float64), ``T_init`` and
every parameter, so a second call with the same inputs reads the file instead
of running ICP.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .baselines import xyz64

__all__ = ["RefineResult", "refine_ground_truth", "registration_fitness"]

_DEFAULTS = {"icp": (0.05, 0.2), "gicp": (0.25, 1.0)}
_CACHE_VERSION = 1


@dataclass(frozen=True)
class RefineResult:
    """What :func:`refine_ground_truth` returns.

    Attributes:
        T: ``(4, 4)`` float64 refined source -> target transform.
        converged: small_gicp's convergence flag (step below the epsilons
            before ``max_iterations``).
        iterations: ICP iterations run.
        num_inliers: small_gicp's inlier count in the last iteration.
        fitness, rmse: fraction of the voxelised source points with a
            voxelised target point within ``max_corr`` under ``T``, and the
            RMS distance of those (Open3D's definitions).
        fitness_init, rmse_init: the same under ``T_init``.
        params: the parameters used (voxel, max_corr, method, ...).
        cached: whether this result was read from the cache.
    """

    T: np.ndarray
    converged: bool
    iterations: int
    num_inliers: int
    fitness: float
    rmse: float
    fitness_init: float
    rmse_init: float
    params: dict[str, Any]
    cached: bool = False


def _check_T(T: Any) -> np.ndarray:
    M = np.array(T, dtype=np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise ValueError(f"T_init: expected a finite (4, 4) matrix, got shape {M.shape}")
    if not np.allclose(M[3], [0, 0, 0, 1]):
        raise ValueError(f"T_init: the last row must be [0, 0, 0, 1], got {M[3].tolist()}")
    return M


def _import_small_gicp() -> Any:
    try:
        import small_gicp
    except ImportError as exc:
        raise ImportError("refine_ground_truth needs small_gicp: pip install small_gicp") from exc
    return small_gicp


def registration_fitness(source: np.ndarray, target: np.ndarray, T: np.ndarray, max_corr: float) -> tuple[float, float]:
    """(fitness, inlier RMSE) of ``T``: fraction of ``source`` points with a ``target`` point within ``max_corr``."""
    from scipy.spatial import cKDTree

    moved = source @ T[:3, :3].T + T[:3, 3]
    d, _ = cKDTree(target).query(moved, k=1, distance_upper_bound=max_corr)
    ok = np.isfinite(d)
    fitness = float(ok.mean()) if len(d) else 0.0
    rmse = float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else 0.0
    return fitness, rmse


def _small_gicp_version() -> str:
    try:
        from importlib.metadata import version

        return version("small_gicp")
    except Exception:  # not installed as a distribution (e.g. a source build on sys.path)
        return "unknown"


def _cache_key(src: np.ndarray, tgt: np.ndarray, T_init: np.ndarray, params: dict[str, Any], version: str) -> str:
    h = hashlib.sha256()
    h.update(f"lidarreg.evaluation.ground_truth v{_CACHE_VERSION} small_gicp {version}\n".encode())
    for a in (src, tgt, T_init):
        h.update(str(a.shape).encode())
        h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
    h.update(json.dumps(params, sort_keys=True).encode())
    return h.hexdigest()


def _read_cache(path: Path) -> RefineResult | None:
    try:
        with open(path, encoding="utf-8") as f:
            d = json.load(f)
        T = np.array(d["T"], dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError("bad T")
        d["T"] = T
        d["cached"] = True
        return RefineResult(**d)
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        warnings.warn(f"refine_ground_truth: ignoring the unreadable cache file {path}: {exc}", stacklevel=3)
        return None


def _write_cache(path: Path, result: RefineResult) -> None:
    d = asdict(result)
    d["T"] = result.T.tolist()
    d.pop("cached")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".json")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(d, f, indent=1)
        os.replace(tmp, path)  # atomic: concurrent writers of the same key cannot leave half a file
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def refine_ground_truth(
    source: np.ndarray,
    target: np.ndarray,
    T_init: np.ndarray,
    *,
    voxel: float | None = None,
    max_corr: float | None = None,
    method: Literal["icp", "gicp"] = "icp",
    max_iterations: int = 200,
    rotation_epsilon: float = 1e-5,
    translation_epsilon: float = 1e-5,
    num_neighbors: int = 20,
    num_threads: int = 1,
    cache_dir: str | os.PathLike[str] | None = None,
) -> RefineResult:
    """Refine a source -> target transform with small_gicp, starting from ``T_init``.

    Both clouds are voxelised (``voxel``, centroid per voxel, single-threaded),
    a k-d tree is built on the target (and, for GICP, covariances from
    ``num_neighbors`` neighbours), then ``small_gicp.align(target, source,
    tree, T_init, ...)`` iterates until the
    update is below ``rotation_epsilon`` (rad) and ``translation_epsilon`` (m)
    or ``max_iterations`` is reached.

    Args:
        source, target: ``(N, >=3)`` points (only x, y, z are used), each in its own scan frame.
        T_init: ``(4, 4)`` initial source -> target transform (``p_t = R p_s + t``),
            e.g. ``inv(P_target) @ P_source`` from the pose files.
        voxel: downsampling voxel in metres; default 0.05 (icp) / 0.25 (gicp).
        max_corr: maximum correspondence distance in metres; default 0.2 (icp) / 1.0 (gicp).
        method: ``"icp"`` (point-to-point, the benchmarks' protocol) or ``"gicp"``.
        max_iterations: 200 (as FCGF's ICP).
        rotation_epsilon, translation_epsilon: convergence thresholds on the
            update (1e-5 rad, 1e-5 m; small_gicp's own defaults, 0.1 deg and
            1 mm, stop point-to-point ICP too early for ground truth).
        num_neighbors: neighbours for the GICP covariances (20, small_gicp's default).
        num_threads: small_gicp threads; 1 (default) is deterministic, more
            threads make the voxelisation order, hence the result, vary slightly.
        cache_dir: folder of cached results (``<sha256>.json``, ``~`` expanded); ``None``: no cache.

    Returns:
        :class:`RefineResult` (``T``, convergence, fitness before and after).

    Raises:
        ValueError: bad shapes, non-finite points or ``T_init``, unknown method,
            non-positive voxel / max_corr.
        ImportError: small_gicp is not installed.
    """
    if method not in _DEFAULTS:
        raise ValueError(f"method: expected 'icp' or 'gicp', got {method!r}")
    src = xyz64("source", source)
    tgt = xyz64("target", target)
    T0 = _check_T(T_init)
    voxel = _DEFAULTS[method][0] if voxel is None else float(voxel)
    max_corr = _DEFAULTS[method][1] if max_corr is None else float(max_corr)
    if not (voxel > 0 and max_corr > 0):
        raise ValueError(f"voxel and max_corr must be positive, got voxel={voxel}, max_corr={max_corr}")
    if int(max_iterations) < 1:
        raise ValueError(f"max_iterations: expected >= 1, got {max_iterations}")
    params = {
        "method": method,
        "voxel": voxel,
        "max_corr": max_corr,
        "max_iterations": int(max_iterations),
        "rotation_epsilon": float(rotation_epsilon),
        "translation_epsilon": float(translation_epsilon),
        "num_threads": int(num_threads),
    }
    if method == "gicp":
        params["num_neighbors"] = int(num_neighbors)
    small_gicp = _import_small_gicp()
    cache_path = None
    if cache_dir is not None:
        version = _small_gicp_version()
        cache_path = Path(cache_dir).expanduser() / f"{_cache_key(src, tgt, T0, params, str(version))}.json"
        hit = _read_cache(cache_path)
        if hit is not None:
            return hit

    src_pc = small_gicp.voxelgrid_sampling(small_gicp.PointCloud(src), voxel, num_threads=1)
    tgt_pc = small_gicp.voxelgrid_sampling(small_gicp.PointCloud(tgt), voxel, num_threads=1)
    if src_pc.size() == 0 or tgt_pc.size() == 0:
        raise ValueError(f"no points left after voxelisation at {voxel} m (coordinates beyond the 21-bit voxel range?)")
    tree = small_gicp.KdTree(tgt_pc, num_threads=int(num_threads))
    if method == "gicp":
        small_gicp.estimate_covariances(tgt_pc, tree, num_neighbors=num_neighbors, num_threads=int(num_threads))
        small_gicp.estimate_covariances(src_pc, num_neighbors=num_neighbors, num_threads=int(num_threads))
    result = small_gicp.align(
        tgt_pc,
        src_pc,
        tree,
        init_T_target_source=T0,
        registration_type="ICP" if method == "icp" else "GICP",
        max_correspondence_distance=max_corr,
        num_threads=int(num_threads),
        max_iterations=int(max_iterations),
        rotation_epsilon=float(rotation_epsilon),
        translation_epsilon=float(translation_epsilon),
    )
    src_d = np.asarray(src_pc.points())[:, :3]
    tgt_d = np.asarray(tgt_pc.points())[:, :3]
    T = np.array(result.T_target_source, dtype=np.float64)
    fit0, rmse0 = registration_fitness(src_d, tgt_d, T0, max_corr)
    fit1, rmse1 = registration_fitness(src_d, tgt_d, T, max_corr)
    out = RefineResult(
        T=T,
        converged=bool(result.converged),
        iterations=int(result.iterations),
        num_inliers=int(result.num_inliers),
        fitness=fit1,
        rmse=rmse1,
        fitness_init=fit0,
        rmse_init=rmse0,
        params=params,
    )
    if cache_path is not None:
        _write_cache(cache_path, out)
    return out
