"""The real scans of ../shared/data, shared by the tests and the benchmarks (no pytest here)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def kitti_path(frame: int) -> Path:
    return DATA / "kitti_hdl64_6frames" / f"{frame:06d}.bin"


def av2_to_up_lidar(points: np.ndarray) -> np.ndarray:
    """Argoverse 2 sweeps are in the ego frame: move them into the up_lidar frame."""
    import pyarrow.feather as feather

    calib = feather.read_table(DATA / "av2_pair" / "calibration" / "egovehicle_SE3_sensor.feather").to_pydict()
    i = calib["sensor_name"].index("up_lidar")
    w, x, y, z = (calib[k][i] for k in ("qw", "qx", "qy", "qz"))
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    t = np.array([calib["tx_m"][i], calib["ty_m"][i], calib["tz_m"][i]])
    out = points.copy()
    out[:, :3] = ((points[:, :3].astype(np.float64) - t) @ R).astype(np.float32)
    return out


def real_scans() -> list[tuple[str, np.ndarray, str, np.ndarray | None]]:
    """(name, points (N, C) float32, sensor preset, ring or None) for every scan in ../shared/data.

    Argoverse 2 sweeps are moved into the up_lidar frame; Argoverse 1 stays in its
    ego frame (no calibration is bundled); the fast_gicp PCD scans are HDL-32E scans.
    """
    from lidarreg.data.io import read_points

    out = []
    for f in range(6):
        if kitti_path(f).exists():
            out.append((f"kitti/{f:06d}.bin", read_points(kitti_path(f)), "hdl64", None))
    for path in sorted((DATA / "nuscenes_sweep").glob("*.pcd.bin")):
        p, info = read_points(path, with_info=True)
        out.append(("nuscenes/LIDAR_TOP.pcd.bin", p, "hdl32", p[:, info.names.index("ring")]))
    for path in sorted((DATA / "av2_pair" / "sensors" / "lidar").glob("*.feather")):
        p, info = read_points(path, with_info=True)
        out.append((f"av2/{path.name}", av2_to_up_lidar(p), "av2", p[:, info.names.index("laser_number")]))
    for path in sorted((DATA / "argoverse1_sweep").glob("*.ply")):
        p, info = read_points(path, with_info=True)
        out.append((f"argoverse1/{path.name}", p, "av2", p[:, info.names.index("laser_number")]))
    for path in sorted((DATA / "fastgicp_pcd").glob("*.pcd")):
        out.append((f"fastgicp/{path.name}", read_points(path), "hdl32", None))
    return out


#: the pairs (source frame, target frame) of the KITTI frames that the trained-network properties use
PROPERTY_PAIRS = ((0, 5), (1, 4), (0, 2))
#: the yaw (degrees) applied to the target in the yaw-equivariance property
PROPERTY_YAW_DEG = 10.0


def trained_properties(register, scans) -> dict[str, float]:
    """Properties of a trained registration network on real scans (the worst over PROPERTY_PAIRS).

    Args:
        register: ``register(source (N, C), target (M, C)) -> (4, 4)`` source->target.
        scans: ``{frame: (N, 4) points}`` holding the frames of PROPERTY_PAIRS.

    Returns:
        ``inverse_rte`` / ``inverse_rre``: how far ``register(a, b) @ register(b, a)`` is from
        the identity (m, degrees); ``yaw_rte`` / ``yaw_rre``: how far the estimate for a target
        yawed by PROPERTY_YAW_DEG about its origin is from that yaw applied to the estimate
        for the original target (the true motion changes exactly so).
    """
    from lidarreg.evaluation.metrics import registration_errors

    c, s = np.cos(np.radians(PROPERTY_YAW_DEG)), np.sin(np.radians(PROPERTY_YAW_DEG))
    Y = np.eye(4)
    Y[:2, :2] = [[c, -s], [s, c]]
    out = {"inverse_rte": 0.0, "inverse_rre": 0.0, "yaw_rte": 0.0, "yaw_rre": 0.0}
    for a, b in PROPERTY_PAIRS:
        ab = np.asarray(register(scans[a], scans[b]), dtype=np.float64)
        ba = np.asarray(register(scans[b], scans[a]), dtype=np.float64)
        rte, rre = registration_errors(ab @ ba, np.eye(4))
        out["inverse_rte"], out["inverse_rre"] = max(out["inverse_rte"], rte[0]), max(out["inverse_rre"], rre[0])
        yawed = scans[b].copy()
        yawed[:, :3] = (yawed[:, :3].astype(np.float64) @ Y[:3, :3].T).astype(np.float32)
        ay = np.asarray(register(scans[a], yawed), dtype=np.float64)
        rte, rre = registration_errors(ay, Y @ ab)
        out["yaw_rte"], out["yaw_rre"] = max(out["yaw_rte"], rte[0]), max(out["yaw_rre"], rre[0])
    return {k: float(v) for k, v in out.items()}
