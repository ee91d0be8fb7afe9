"""Pair protocols (which scans are registered against which) and the published pair lists.

A :class:`Pair` says: register scan ``source_index`` onto scan
``target_index``; ``T_source_to_target`` (4x4) maps source points into the
target frame (``p_t = R p_s + t``, see ``docs/conventions.md``). From LiDAR
poses ``P_i`` (LiDAR frame of scan i -> world)::

    T_source_to_target = inv(P_target) @ P_source

Protocols (callables that yield pairs; ``.pairs(data)`` gives a list):

* :class:`FrameGap` ``(k)``: ``i -> i + k`` (HRegNet / RegFormer KITTI protocol, k = 10);
* :class:`MinDistance` ``(d)``: each start frame with the first later frame at
  least ``d`` metres away (the ">= 10 m" KITTI protocol of FCGF / DGR /
  Predator / GeoTransformer, without their off-by-one; see the class);
* :class:`Consecutive`: ``i -> i + 1``.

``data`` is a :mod:`lidarreg.data.datasets` dataset (its ``poses`` and
``segment_ids`` are used, no points are read) or poses: an ``(N, 4, 4)``
array or a list of ``(4, 4)`` / ``None``. Frames without a pose (``None`` or
non-finite) are never paired, and scans of different segments (scenes, logs)
are never paired.

Published lists: :func:`read_hregnet_list`, :func:`read_geotransformer_pkl`.
"""

from __future__ import annotations

import importlib
import os
import pickle
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, BinaryIO, Literal

import numpy as np

__all__ = [
    "Consecutive",
    "FrameGap",
    "MinDistance",
    "Pair",
    "PairProtocol",
    "load_numpy_pickle",
    "read_geotransformer_pkl",
    "read_hregnet_list",
    "relative_transform",
]


@dataclass(frozen=True, eq=False)
class Pair:
    """Register scan ``source_index`` onto scan ``target_index``.

    Attributes:
        source_index, target_index: scan indices (dataset positions, or the
            frame numbers of a published list).
        T_source_to_target: ``(4, 4)`` float64, maps source points into the target frame.
        metadata: protocol name and parameters, ``segment``, ``distance`` (m,
            between the two sensor origins) or the list's own fields.
    """

    source_index: int
    target_index: int
    T_source_to_target: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)


def relative_transform(pose_source: np.ndarray, pose_target: np.ndarray) -> np.ndarray:
    """``inv(P_target) @ P_source`` for rigid (4, 4) poses (the inverse uses R^T)."""
    Pt = np.asarray(pose_target, dtype=np.float64)
    Ps = np.asarray(pose_source, dtype=np.float64)
    inv = np.eye(4)
    inv[:3, :3] = Pt[:3, :3].T
    inv[:3, 3] = -Pt[:3, :3].T @ Pt[:3, 3]
    return inv @ Ps


def _poses_and_segments(data: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[str, ...] | None]:
    """(poses (N, 4, 4) with NaN where missing, valid (N,), segment ids (N,), segment names)."""
    names = None
    if hasattr(data, "poses") and hasattr(data, "__len__") and not isinstance(data, np.ndarray):
        if data.poses is None:
            raise ValueError(f"{type(data).__name__} has no poses: a pair protocol needs them")
        poses = np.asarray(data.poses, dtype=np.float64)
        seg = getattr(data, "segment_ids", None)
        names = getattr(data, "segment_names", None)
    else:
        if isinstance(data, np.ndarray):
            poses = np.asarray(data, dtype=np.float64)
        else:
            items = list(data)
            poses = np.full((len(items), 4, 4), np.nan)
            for i, p in enumerate(items):
                if p is not None:
                    a = np.asarray(p, dtype=np.float64)
                    if a.shape != (4, 4):
                        raise ValueError(f"poses[{i}]: expected shape (4, 4), got {a.shape}")
                    poses[i] = a
        seg = None
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses: expected shape (N, 4, 4), got {poses.shape}")
    seg = np.zeros(len(poses), dtype=np.int64) if seg is None else np.asarray(seg, dtype=np.int64)
    if seg.shape != (len(poses),):
        raise ValueError(f"segment_ids: expected shape ({len(poses)},), got {seg.shape}")
    valid = np.all(np.isfinite(poses.reshape(len(poses), -1)), axis=1)
    return poses, valid, seg, (tuple(names) if names is not None else None)


class PairProtocol:
    """Base class: ``protocol(data)`` yields :class:`Pair`; ``protocol.pairs(data)`` returns a list."""

    name = "protocol"

    def _index_pairs(self, poses: np.ndarray, valid: np.ndarray, seg: np.ndarray) -> Iterator[tuple[int, int]]:
        raise NotImplementedError

    def _params(self) -> dict[str, Any]:
        return {}

    def __call__(self, data: Any) -> Iterator[Pair]:
        poses, valid, seg, names = _poses_and_segments(data)
        for i, j in self._index_pairs(poses, valid, seg):
            s = int(seg[i])
            yield Pair(
                source_index=int(i),
                target_index=int(j),
                T_source_to_target=relative_transform(poses[i], poses[j]),
                metadata={
                    "protocol": self.name,
                    **self._params(),
                    "segment": names[s] if names is not None and s < len(names) else s,
                    "distance": float(np.linalg.norm(poses[j, :3, 3] - poses[i, :3, 3])),
                },
            )

    def pairs(self, data: Any) -> list[Pair]:
        return list(self(data))

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self._params().items())
        return f"{type(self).__name__}({args})"


class FrameGap(PairProtocol):
    """Every frame ``i`` paired with ``i + k`` (``k = 10``: the HRegNet / RegFormer KITTI protocol).

    Source ``i``, target ``i + k``, both in the same segment and with poses.
    KITTI 08-10 with ``k = 10`` give 4061 + 1581 + 1191 = 6833 test pairs.
    """

    name = "frame_gap"

    def __init__(self, k: int = 10) -> None:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ValueError(f"k: expected an integer >= 1, got {k!r}")
        self.k = int(k)

    def _params(self) -> dict[str, Any]:
        return {"k": self.k}

    def _index_pairs(self, poses, valid, seg):
        k = self.k
        for i in range(len(poses) - k):
            if valid[i] and valid[i + k] and seg[i] == seg[i + k]:
                yield i, i + k


class Consecutive(FrameGap):
    """Every frame ``i`` paired with ``i + 1`` (odometry)."""

    name = "consecutive"

    def __init__(self) -> None:
        super().__init__(1)

    def _params(self) -> dict[str, Any]:
        return {}


class MinDistance(PairProtocol):
    """Pairs of frames at least ``d`` metres apart (the ">= 10 m" KITTI protocol).

    Distances are between the sensor origins of the poses (``P[:3, 3]``; for
    :class:`~lidarreg.data.datasets.KITTIOdometry` the LiDAR, for the raw KITTI
    pose files the camera 0, about 0.27 m from it).

    Rule (``rule="at_least"``, default): the target of start frame ``i`` is
    the **first** frame ``j > i`` of the same segment, with ``j - i <= max_gap``,
    whose distance to ``i`` is ``>= d``. No such frame (the vehicle stands
    still, or the segment ends): no pair for ``i``.

    Starts (``start="chain"``, default, as FCGF): the first frame starts; after
    a pair ``(i, j)`` the next start is ``j + 1``; after a start without a
    target it is ``i + 1``. So pairs do not share frames, like the published
    555-pair test list. ``start="every"``: every frame starts a pair
    (overlapping pairs, about ``d / speed`` times more of them).

    ``rule="fcgf"`` reproduces the code of FCGF / DGR / Predator /
    GeoTransformer (and D3Feat, 3DFeatNet) that generated the published lists:
    it looks for the first frame in ``i .. i + max_gap - 1`` **more than** ``d``
    away, and takes the frame **before** it (``next_time[0] + curr_time - 1``),
    so the published "10 m" pairs are in fact 8.6 - 10 m apart. With
    ``start="chain"`` and the camera-0 poses of the KITTI ground truth this
    gives exactly the pairs of ``geotransformer_kitti_test.pkl`` (sequences 09
    and 10; in 08 those codes also drop the pair (15, 58) by hand). A start
    whose "frame before" is itself gives no pair.

    Args:
        d: the distance in metres (10).
        start: ``"chain"`` or ``"every"``.
        rule: ``"at_least"`` or ``"fcgf"``.
        max_gap: the furthest frame looked at, in frames (100, as FCGF); ``None``: no limit.
    """

    name = "min_distance"

    def __init__(
        self,
        d: float = 10.0,
        *,
        start: Literal["chain", "every"] = "chain",
        rule: Literal["at_least", "fcgf"] = "at_least",
        max_gap: int | None = 100,
    ) -> None:
        if not np.isfinite(d) or d <= 0:
            raise ValueError(f"d: expected a positive distance in metres, got {d!r}")
        if start not in ("chain", "every"):
            raise ValueError(f"start: expected 'chain' or 'every', got {start!r}")
        if rule not in ("at_least", "fcgf"):
            raise ValueError(f"rule: expected 'at_least' or 'fcgf', got {rule!r}")
        if max_gap is not None and (isinstance(max_gap, bool) or int(max_gap) != max_gap or max_gap < 1):
            raise ValueError(f"max_gap: expected an integer >= 1 or None, got {max_gap!r}")
        self.d = float(d)
        self.start = start
        self.rule = rule
        self.max_gap = None if max_gap is None else int(max_gap)

    def _params(self) -> dict[str, Any]:
        return {"d": self.d, "start": self.start, "rule": self.rule, "max_gap": self.max_gap}

    def _target(self, i: int, pos: np.ndarray, valid: np.ndarray, seg: np.ndarray) -> int | None:
        n = len(pos)
        if self.rule == "at_least":
            stop = n if self.max_gap is None else min(n, i + self.max_gap + 1)
            cand = np.arange(i + 1, stop)
        else:  # FCGF: the window curr_time : curr_time + 100 includes the start itself
            stop = n if self.max_gap is None else min(n, i + self.max_gap)
            cand = np.arange(i, stop)
        cand = cand[seg[cand] == seg[i]]
        if cand.size == 0:
            return None
        dist = np.linalg.norm(pos[cand] - pos[i], axis=1)
        ok = valid[cand]
        if self.rule == "at_least":
            hit = np.flatnonzero(ok & (dist >= self.d))
            return int(cand[hit[0]]) if hit.size else None
        hit = np.flatnonzero(ok & (dist > self.d))
        if hit.size == 0:
            return None
        j = int(cand[hit[0]]) - 1
        return j if j > i and valid[j] else None

    def _index_pairs(self, poses, valid, seg):
        pos = poses[:, :3, 3]
        n = len(poses)
        i = 0
        while i < n:
            j = self._target(i, pos, valid, seg) if valid[i] else None
            if j is not None:
                yield i, j
            if self.start == "chain" and j is not None:
                i = j + 1
            else:
                i += 1


# -- published lists -----------------------------------------------------------------------------


def read_hregnet_list(path: str | os.PathLike[str], *, sequence: int | None = None) -> list[Pair]:
    """Read an HRegNet / RegFormer KITTI pair list (``data/kitti_list/<seq>.txt``).

    Each line is ``src_frame dst_frame`` then the 12 numbers of the row-major
    3x4 ``[R | t]`` mapping the source scan into the target scan's frame, in
    the **LiDAR** frame (ICP-refined ground truth). ``metadata`` has
    ``"list": "hregnet"``, ``"sequence"`` (the argument, or the number at the
    end of the file name, or None) and ``"line"``.

    Raises:
        ValueError: a line without 14 fields, non-integer frames, non-numbers.
    """
    name = os.fspath(path)
    if sequence is None:
        m = re.search(r"(\d+)$", os.path.splitext(os.path.basename(name))[0])
        sequence = int(m.group(1)) if m else None
    out = []
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            tok = line.split()
            if not tok:
                continue
            if len(tok) != 14:
                raise ValueError(f"{name}: line {lineno}: expected 14 fields (src dst + 12 numbers), got {len(tok)}")
            try:
                src, dst = int(tok[0]), int(tok[1])
                values = [float(t) for t in tok[2:]]
            except ValueError:
                raise ValueError(f"{name}: line {lineno}: expected two frame numbers and 12 numbers") from None
            T = np.eye(4)
            T[:3, :] = np.array(values).reshape(3, 4)
            if not np.all(np.isfinite(T)):
                raise ValueError(f"{name}: line {lineno}: non-finite transform")
            out.append(Pair(src, dst, T, {"list": "hregnet", "sequence": sequence, "line": lineno}))
    return out


def _numpy_global(module: str, attr: str) -> Any:
    """numpy.core was renamed numpy._core in NumPy 2: resolve either spelling on any version."""
    # the NumPy 2 spelling first (importing numpy.core there is deprecated), then the NumPy 1 one
    for mod in (module.replace("numpy.core", "numpy._core"), module.replace("numpy._core", "numpy.core")):
        try:
            return getattr(importlib.import_module(mod), attr)
        except (ImportError, AttributeError):
            continue
    raise pickle.UnpicklingError(f"cannot resolve {module}.{attr}")


def _safe_dtype(*args: Any) -> np.dtype:
    dt = np.dtype(*args)
    if dt.hasobject:
        raise pickle.UnpicklingError("refusing an object dtype in a pickle (only numeric numpy arrays are admitted)")
    return dt


def _latin1_encode(obj: str, encoding: str = "utf-8") -> bytes:
    # protocol-2 pickles spell bytes as _codecs.encode(str, "latin1")
    if encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError(f"refusing _codecs.encode with encoding {encoding!r}")
    return obj.encode("latin1")


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """Admits the globals that numpy arrays, dtypes and scalars need, nothing else.

    ``ndarray.__reduce__`` pickles ``numpy.core.multiarray._reconstruct(numpy.ndarray,
    ...)`` then a ``BUILD`` with a ``numpy.dtype``; protocol 5 uses
    ``numpy.core.numeric._frombuffer``; numpy scalars (``np.int64(14)``) use
    ``numpy.core.multiarray.scalar``; protocol 2 spells bytes with
    ``_codecs.encode``. NumPy 2 writes ``numpy._core`` for ``numpy.core``.
    Object dtypes are refused.
    """

    _ALLOWED = {
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
        ("_codecs", "encode"),
    }

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in self._ALLOWED:
            raise pickle.UnpicklingError(
                f"refusing to unpickle {module}.{name}: only numpy arrays, dtypes and scalars are admitted"
            )
        if (module, name) == ("numpy", "dtype"):
            return _safe_dtype
        if module == "_codecs":
            return _latin1_encode
        return _numpy_global(module, name)


def load_numpy_pickle(file: str | os.PathLike[str] | BinaryIO) -> Any:
    """Unpickle built-in containers and numbers plus numpy arrays / scalars, nothing else.

    Any other global (``os.system``, ``builtins.eval``, classes, object
    arrays, ...) raises ``pickle.UnpicklingError`` before it is called.
    """
    if hasattr(file, "read"):
        return _NumpyOnlyUnpickler(file).load()  # type: ignore[arg-type]
    with open(file, "rb") as f:
        return _NumpyOnlyUnpickler(f).load()


def read_geotransformer_pkl(path: str | os.PathLike[str]) -> list[Pair]:
    """Read GeoTransformer's KITTI metadata pickle (``data/Kitti/metadata/test.pkl``).

    The file is a list of dicts ``seq_id, frame0, frame1, transform, pcd0,
    pcd1`` with ``frame0 > frame1``; GeoTransformer loads ``pcd0`` as the
    reference (target) and ``pcd1`` as the source, and ``transform`` maps the
    source into the reference frame (LiDAR frame, ICP-refined). So each
    :class:`Pair` has ``source_index = frame1``, ``target_index = frame0``,
    ``T_source_to_target = transform``; ``metadata`` has ``"list":
    "geotransformer"``, ``"sequence"`` (``seq_id``), ``"source_file"``
    (``pcd1``) and ``"target_file"`` (``pcd0``).

    The pickle is read with :func:`load_numpy_pickle` (numpy arrays only).

    Raises:
        pickle.UnpicklingError: the pickle needs anything but numpy.
        ValueError: not a list of such dicts, or a transform that is not 4x4.
    """
    data = load_numpy_pickle(path)
    name = os.fspath(path)
    if not isinstance(data, list):
        raise ValueError(f"{name}: expected a list of pair dicts, got {type(data).__name__}")
    out = []
    for k, item in enumerate(data):
        if not isinstance(item, dict) or not {"seq_id", "frame0", "frame1", "transform"} <= set(item):
            raise ValueError(f"{name}: item {k}: expected a dict with seq_id, frame0, frame1, transform")
        T = np.asarray(item["transform"], dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"{name}: item {k}: transform must be a finite 4x4 array, got shape {T.shape}")
        out.append(
            Pair(
                source_index=int(item["frame1"]),
                target_index=int(item["frame0"]),
                T_source_to_target=T,
                metadata={
                    "list": "geotransformer",
                    "sequence": int(item["seq_id"]),
                    "source_file": item.get("pcd1"),
                    "target_file": item.get("pcd0"),
                },
            )
        )
    return out


