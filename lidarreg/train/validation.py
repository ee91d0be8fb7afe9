"""Validation while training: held-out simulated drives, both directions, per-level errors.

:class:`Validator` simulates (once, with an on-disk scan cache) ``pairs_per_seed`` pairs
``gap`` frames apart of every drive in :attr:`ValidationConfig.seeds`, seeds the training
data never uses, and scores a model on them in both directions:

* ``rr`` (RTE < 2 m and RRE < 5 deg), ``rte_mean`` / ``rre_mean`` of the successes and
  ``rte_mean_all`` / ``rre_mean_all`` over all pairs, of the output pose; ``rr_forward`` /
  ``rr_reverse``, ``rte_mean_all_forward`` / ``_reverse``, ``rre_mean_all_forward`` /
  ``_reverse`` per direction;
* ``rte_l{l}`` / ``rre_l{l}``: the mean errors of every level's pose (0 finest, 3 the
  initial pose);
* the translation diagnostic: ``corr_x`` / ``corr_y`` / ``corr_z``, the correlation of the
  estimated and the true translation per axis (of the output and, ``_l3``, of the initial
  pose), and ``constant_rte``, the mean RTE of the best constant translation (the oracle
  mean of the pairs): a network that has not learned translation is no better than it;
* the true-pose injection test (``inject_*``): the network run with the true pose given as
  its initial pose, i.e. what its refiner makes of a perfect start; and ``inject_offset_*``,
  the same from the true pose moved by :data:`INJECT_OFFSET` (0.5 m, 1 deg of yaw, the sign
  alternating over the pairs): a refiner that corrects ends below 0.5 m / 1 deg, one that
  does not stays there.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from lidarreg.evaluation.metrics import registration_errors

from .config import ValidationConfig

__all__ = ["INJECT_OFFSET", "RR_MAX_RRE_DEG", "RR_MAX_RTE_M", "Validator", "as_scalars", "best_key", "is_better",
           "offset_poses", "read_validation", "score_estimates", "threshold_error"]

#: the registration-recall thresholds of the simulator benchmarks (KITTI, 10 frames)
RR_MAX_RTE_M, RR_MAX_RRE_DEG = 2.0, 5.0

#: (x, y metres, yaw degrees) of the offset start of the ``inject_offset_*`` test
INJECT_OFFSET = (0.4, 0.3, 1.0)


def offset_poses(T: np.ndarray) -> np.ndarray:
    """The (P, 4, 4) poses ``T`` moved off by exactly +-INJECT_OFFSET (RTE 0.5 m, RRE 1 deg; the sign
    alternates over the poses): the starts of the ``inject_offset_*`` test."""
    from lidarreg.data.augment import euler_zyx_to_matrix

    out = np.array(T, dtype=np.float64, copy=True)
    for i in range(len(out)):
        sign = 1.0 if i % 2 == 0 else -1.0
        out[i, :3, :3] = euler_zyx_to_matrix(np.radians(sign * INJECT_OFFSET[2]), 0.0, 0.0) @ out[i, :3, :3]
        out[i, 0, 3] += sign * INJECT_OFFSET[0]
        out[i, 1, 3] += sign * INJECT_OFFSET[1]
    return out


def _corr(a: np.ndarray, b: np.ndarray) -> float | None:
    return float(np.corrcoef(a, b)[0, 1]) if a.std() > 1e-9 and b.std() > 1e-9 else None


def score_estimates(est: np.ndarray, gt: np.ndarray, prefix: str = "") -> dict[str, float | None]:
    """RR, mean RTE / RRE (of the successes and of all pairs) and the translation diagnostic of
    (P, 4, 4) estimates against (P, 4, 4) ground truths; keys start with ``prefix``."""
    rte, rre = registration_errors(est, gt)
    ok = (rte < RR_MAX_RTE_M) & (rre < RR_MAX_RRE_DEG)
    out: dict[str, float | None] = {
        "rr": float(ok.mean()),
        "rte_mean": float(rte[ok].mean()) if ok.any() else None,
        "rre_mean": float(rre[ok].mean()) if ok.any() else None,
        "rte_mean_all": float(rte.mean()),
        "rre_mean_all": float(rre.mean()),
    }
    for i, axis in enumerate("xyz"):
        out[f"corr_{axis}"] = _corr(est[:, i, 3], gt[:, i, 3])
    return {f"{prefix}{k}": v for k, v in out.items()}


class Validator:
    """The validation set of a :class:`ValidationConfig` and its scoring (see the module docstring).

    Args:
        cfg: the validation settings.
        sensor: a simulator preset name or :class:`lidarreg.data.sim.LidarModel`.
        cache_dir: folder of the scan cache (None: simulate every time the set is built).
        batch: pairs per forward pass.
    """

    def __init__(self, cfg: ValidationConfig, sensor: Any, cache_dir: str | os.PathLike | None = None,
                 batch: int = 4) -> None:
        self.cfg = cfg
        self.sensor = sensor
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.batch = int(batch)
        self._pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray, str]] | None = None

    # ------------------------------------------------------------------- the set
    def _scan(self, sim, seed: int, frame: int, traj) -> tuple[np.ndarray, np.ndarray]:
        from lidarreg.data.sim.dataset import cached_scan

        path = None
        if self.cache_dir is not None:
            import dataclasses

            model = self.sensor if isinstance(self.sensor, str) else dataclasses.asdict(self.sensor)
            key = json.dumps({"format": "val-scans-2", "sensor": model, "seed": int(seed)}, sort_keys=True, default=str)
            path = self.cache_dir / ("val_" + hashlib.sha256(key.encode()).hexdigest()[:16]) / f"f{int(frame):05d}.npz"
        points, pose, _ = cached_scan(path, lambda: sim.scan(int(frame), traj))
        return points, pose

    def pairs(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, str]]:
        """``[(source (N, 4), target (M, 4), T (4, 4) float64, "forward" | "reverse"), ...]``."""
        if self._pairs is None:
            from lidarreg.data.sim import Simulator

            c = self.cfg
            spacing = c.gap + 5
            out = []
            for seed in c.seeds:
                sim = Simulator(self.sensor, seed=int(seed))
                traj = sim.trajectory(c.pairs_per_seed * spacing + c.gap + 1)
                for k in range(c.pairs_per_seed):
                    a, b = k * spacing, k * spacing + c.gap
                    (ps, Ps), (pt, Pt) = self._scan(sim, seed, a, traj), self._scan(sim, seed, b, traj)
                    T = np.linalg.inv(Pt) @ Ps
                    out.append((ps, pt, T, "forward"))
                    if c.both_directions:
                        out.append((pt, ps, np.linalg.inv(T), "reverse"))
            self._pairs = out
        return self._pairs

    # ------------------------------------------------------------------ scoring
    @torch.no_grad()
    def _run(self, model, pairs, inject: bool, offset: bool = False) -> list[np.ndarray]:
        """(P, 4, 4) estimates of every level (finest first) of ``model`` on ``pairs`` (``inject``:
        from the true pose, ``offset``: moved by :data:`INJECT_OFFSET`)."""
        starts = np.stack([p[2] for p in pairs])
        if offset:
            starts = offset_poses(starts)
        from lidarreg.geometry import se3_to_qt
        from lidarreg.models.protocol import model_device

        device = model_device(model)
        levels: list[list[np.ndarray]] | None = None
        for i in range(0, len(pairs), self.batch):
            chunk = pairs[i:i + self.batch]
            src = [torch.from_numpy(np.ascontiguousarray(p[0][:, :3])).to(device) for p in chunk]
            tgt = [torch.from_numpy(np.ascontiguousarray(p[1][:, :3])).to(device) for p in chunk]
            kwargs = {}
            if inject:
                q, t = se3_to_qt(torch.from_numpy(starts[i:i + self.batch]).float().to(device))
                kwargs["init_pose"] = (q, t)
            out = model(src, tgt, **kwargs)
            transforms = list(getattr(out, "transforms", None) or [out.transform])
            if levels is None:
                levels = [[] for _ in transforms]
            for lv, T in enumerate(transforms):
                levels[lv].append(T.detach().double().cpu().numpy())
        return [np.concatenate(v) for v in (levels or [])]

    def __call__(self, model) -> dict[str, float | None]:
        """Score ``model`` (any network of the model protocol; restored to its train/eval mode after)."""
        pairs = self.pairs()
        gt = np.stack([p[2] for p in pairs])
        was_training = model.training
        model.eval()
        try:
            levels = self._run(model, pairs, inject=False)
            output_level = int(getattr(getattr(model, "config", None), "output_level", 0))

            def output(levels: list[np.ndarray]) -> np.ndarray:  # the pose the network outputs
                return levels[output_level if output_level < len(levels) else 0]

            est = output(levels)
            res = score_estimates(est, gt)
            res["pairs"] = len(pairs)
            direction = np.array([p[3] for p in pairs])
            for d in ("forward", "reverse"):
                if (direction == d).any():
                    sc = score_estimates(est[direction == d], gt[direction == d])
                    res[f"rr_{d}"] = sc["rr"]
                    res[f"rte_mean_all_{d}"], res[f"rre_mean_all_{d}"] = sc["rte_mean_all"], sc["rre_mean_all"]
            for lv, T in enumerate(levels):
                rte, rre = registration_errors(T, gt)
                res[f"rte_l{lv}"], res[f"rre_l{lv}"] = float(rte.mean()), float(rre.mean())
            if len(levels) > 1:
                coarse = score_estimates(levels[-1], gt)
                for axis in "xyz":
                    res[f"corr_{axis}_l{len(levels) - 1}"] = coarse[f"corr_{axis}"]
            t_gt = gt[:, :3, 3]
            res["constant_rte"] = float(np.linalg.norm(t_gt - t_gt.mean(0), axis=1).mean())
            if self.cfg.inject_true_pose:
                for prefix, offset, keys in (("inject_", False, ("rr", "rte_mean_all", "rre_mean_all")),
                                             ("inject_offset_", True, ("rte_mean_all", "rre_mean_all"))):
                    try:
                        inj = self._run(model, pairs, inject=True, offset=offset)
                    except TypeError:  # a network without an init_pose argument
                        break
                    if not inj:
                        break
                    sc = score_estimates(output(inj), gt, prefix)
                    res.update({prefix + k: sc[prefix + k] for k in keys})
        finally:
            model.train(was_training)
        return res


def threshold_error(rte: float | None, rre: float | None) -> float:
    """``rte / 2 m + rre / 5 deg``: a translation and a rotation error in units of their RR
    thresholds (inf where either is missing)."""
    return float("inf") if rte is None or rre is None else rte / RR_MAX_RTE_M + rre / RR_MAX_RRE_DEG


def best_key(metrics: dict[str, Any]) -> tuple[float, float]:
    """Ordering of validation results: higher RR first, then the lower mean error over all pairs,
    :func:`threshold_error` of ``rte_mean_all`` and ``rre_mean_all`` (so that a checkpoint which
    trades rotation for translation does not win on RTE alone)."""
    err = threshold_error(metrics.get("rte_mean_all"), metrics.get("rre_mean_all"))
    return (float(metrics.get("rr") or 0.0), -err)


def is_better(new: dict[str, Any], old: dict[str, Any] | None) -> bool:
    """Whether validation result ``new`` beats ``old`` (None: no result yet)."""
    return old is None or best_key(new) > best_key(old)


def as_scalars(metrics: dict[str, Any], keys: Sequence[str] | None = None) -> dict[str, float]:
    """The finite numeric entries of a validation result (for TensorBoard)."""
    out = {}
    for k, v in metrics.items():
        if (keys is None or k in keys) and isinstance(v, (int, float)) and np.isfinite(v):
            out[k] = float(v)
    return out


def read_validation(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The validation records of a run (its ``metrics.jsonl``, or the run folder): one dict per
    validation, ``step`` and ``schedule_step`` merged into the results, in step order. Records
    of a run that was rolled back are those that ``metrics.jsonl`` still holds."""
    path = Path(path)
    if path.is_dir():
        path = path / "metrics.jsonl"
    out = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and "val" in rec:
            out.append({"step": rec["step"], "schedule_step": rec.get("schedule_step", rec["step"]), **rec["val"]})
    return sorted(out, key=lambda r: r["step"])
