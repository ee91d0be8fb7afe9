"""Classical registration baselines behind the harness's one interface.

Every method is a callable ``method(source (N, 3+), target (M, 3+), init=None) -> (4, 4)``
that returns the float64 transform mapping ``source`` points into the ``target`` frame
(``p_t = R p_s + t``, ``docs/conventions.md``); ``init`` is an initial source -> target
guess (``None``: the identity). Only x, y, z (columns 0..2) are used. Methods carry a
``name`` and ``uses_init`` (whether an initial guess helps them: the odometry runner
feeds the constant-velocity prediction to those that do).

* :class:`SmallGICP` ``("gicp")``: generalised ICP (plane-to-plane) with
  `small_gicp <https://github.com/koide3/small_gicp>`_: both clouds voxel-downsampled at
  0.25 m, covariances from 20 neighbours, correspondences up to 1.0 m, at most 100
  Gauss-Newton iterations, convergence at 1e-3 rad / 1e-3 m updates (small_gicp's
  defaults), 1 thread.
* :class:`SmallGICP` ``("icp")``: point-to-point ICP, same downsampling and limits.
* :class:`MultiScaleGICP` ``("gicp-multiscale")``: coarse-to-fine GICP, stages of
  (voxel, correspondence distance) (3 m, 15 m), (1.5 m, 6 m), (0.5 m, 2 m), (0.25 m, 1 m),
  each started from the previous stage's result: the coarse stages capture motions of
  10 m and more that single-scale GICP from the identity cannot.
* :class:`KissICPRegistration` ``("kiss-icp")``: KISS-ICP's point-to-map registration
  used pairwise (the target is the map); KISS-ICP is an optional dependency
  (``pip install kiss-icp`` or ``lidarreg[kiss]``), imported only when the method is built.
* :class:`BEVSearchRegistration` ``("bev-search")``: the bird's-eye-view structure search of
  the bundled network alone (:class:`lidarreg.BEVPoseSearch`, ground-levelled, the whole
  circle, from the identity, no learned weight), with the network's projection and search
  settings read from the bundled weights: what the network's coarse pose is without its
  learned layers, the attribution baseline of every report.

Every method also gives a **confidence** in [0, 1] of its pose and whether the pose is
*accepted* (:func:`estimate` -> :class:`Estimate`): the structure the pose lays onto itself
(:class:`lidarreg.layers.confidence.PoseConfidence`), the same measure for every method.

:class:`Refined` polishes any method's estimate with another method started from it;
:func:`make_refiner` ``("gicp")`` is the GICP polish of ``--refine gicp`` (stages (1 m, 3 m)
then (0.25 m, 1 m): it pulls in an estimate 1-2 m off).

All of them start from ``init`` (the identity by default): from the identity, single-scale
ICP methods converge only for small motions (consecutive frames), which is why they trail
learned methods on the 10-frame and 10 m KITTI protocols.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "BASELINES",
    "BEVSearchRegistration",
    "Estimate",
    "MULTISCALE_STAGES",
    "REFINERS",
    "REFINE_STAGES",
    "KissICPRegistration",
    "MultiScaleGICP",
    "Refined",
    "RegistrationMethod",
    "SmallGICP",
    "baseline_name",
    "estimate",
    "make_baseline",
    "make_refiner",
    "score_pose",
]


@runtime_checkable
class RegistrationMethod(Protocol):
    """The interface of every method of the harness (classical or learned)."""

    name: str
    uses_init: bool

    def __call__(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None = None) -> np.ndarray:
        """(N, 3+) source, (M, 3+) target, optional (4, 4) initial guess -> (4, 4) float64 source -> target."""
        ...


def xyz64(name: str, points: Any) -> np.ndarray:
    """x, y, z of (N, 3+) points as a C-contiguous float64 array; ValueError if empty or not finite."""
    a = np.asarray(points)
    if a.ndim != 2 or a.shape[1] < 3:
        raise ValueError(f"{name}: expected an (N, >=3) array of points, got shape {a.shape}")
    if a.shape[0] == 0:
        raise ValueError(f"{name}: no points")
    xyz = np.ascontiguousarray(a[:, :3], dtype=np.float64)
    if not np.all(np.isfinite(xyz)):
        raise ValueError(f"{name}: x, y, z must be finite")
    return xyz


def check_init(init: Any) -> np.ndarray:
    """A finite rigid-looking (4, 4) float64 initial guess (identity for None)."""
    if init is None:
        return np.eye(4)
    M = np.array(init, dtype=np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise ValueError(f"init: expected a finite (4, 4) transform, got shape {M.shape}")
    return M


class Estimate(NamedTuple):
    """A method's pose of one pair with its confidence: ``transform`` (4, 4) float64 source -> target,
    ``confidence`` in [0, 1], ``accepted`` (``confidence`` at or above the threshold)."""

    transform: np.ndarray
    confidence: float
    accepted: bool


_CONFIDENCE: list[Any] = []


def score_pose(source: Any, target: Any, transform: Any) -> Estimate:
    """The :class:`Estimate` of a pose of ``source`` (N, 3+) onto ``target`` (M, 3+): its
    confidence by :class:`lidarreg.layers.confidence.PoseConfidence` (default settings: those of
    the BEV search) on every finite point of both scans."""
    import torch

    from ..layers.confidence import PoseConfidence

    if not _CONFIDENCE:
        _CONFIDENCE.append(PoseConfidence())
    conf = _CONFIDENCE[0]
    T = np.asarray(transform, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"transform: expected (4, 4), got {T.shape}")
    clouds = []
    for a in (source, target):
        xyz = torch.from_numpy(np.ascontiguousarray(np.asarray(a)[:, :3], dtype=np.float32))[None]
        clouds += [xyz, torch.isfinite(xyz).all(-1)]
    c = conf(*clouds, torch.from_numpy(T).float()[None])
    return Estimate(T, float(c[0]), bool(conf.accept(c)[0]))


def estimate(method: Any, source: Any, target: Any, init: np.ndarray | None = None) -> Estimate:
    """``method``'s :class:`Estimate` of a pair: its own ``method.estimate(source, target, init)``
    where it has one (the learned networks report their own confidence), else its transform
    scored by :func:`score_pose`."""
    own = getattr(method, "estimate", None)
    if callable(own):
        return own(source, target, init)
    return score_pose(source, target, np.asarray(method(source, target, init), dtype=np.float64))


@dataclass
class SmallGICP:
    """GICP or point-to-point ICP with small_gicp (see the module docstring for the defaults).

    Args:
        registration_type: ``"gicp"`` (generalised ICP) or ``"icp"`` (point-to-point).
        voxel: downsampling voxel (m), 0.25; both clouds, centroid per voxel.
        max_corr: maximum correspondence distance (m), 1.0.
        max_iterations: 100.
        num_neighbors: neighbours for the GICP covariances, 20.
        rotation_epsilon, translation_epsilon: convergence thresholds (rad, m), 1e-3 each.
        num_threads: small_gicp threads, 1 (deterministic; timings are single-core).
    """

    registration_type: str = "gicp"
    voxel: float = 0.25
    max_corr: float = 1.0
    max_iterations: int = 100
    num_neighbors: int = 20
    rotation_epsilon: float = 1e-3
    translation_epsilon: float = 1e-3
    num_threads: int = 1
    uses_init: bool = field(default=True, init=False)

    def __post_init__(self) -> None:
        if self.registration_type not in ("gicp", "icp"):
            raise ValueError(f"registration_type: expected 'gicp' or 'icp', got {self.registration_type!r}")
        if not (self.voxel > 0 and self.max_corr > 0):
            raise ValueError(f"voxel and max_corr must be positive, got voxel={self.voxel}, max_corr={self.max_corr}")
        if int(self.max_iterations) < 1:
            raise ValueError(f"max_iterations: expected >= 1, got {self.max_iterations}")
        try:
            import small_gicp  # noqa: F401
        except ImportError as exc:  # pragma: no cover - a core dependency
            raise ImportError(f"the {self.registration_type} baseline needs small_gicp: pip install small_gicp") from exc

    @property
    def name(self) -> str:
        return self.registration_type

    def __call__(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None = None) -> np.ndarray:
        import small_gicp

        src = xyz64("source", source)
        tgt = xyz64("target", target)
        T0 = check_init(init)
        nt = int(self.num_threads)
        src_pc = small_gicp.voxelgrid_sampling(small_gicp.PointCloud(src), self.voxel, num_threads=nt)
        tgt_pc = small_gicp.voxelgrid_sampling(small_gicp.PointCloud(tgt), self.voxel, num_threads=nt)
        if src_pc.size() == 0 or tgt_pc.size() == 0:
            raise ValueError(f"no points left after voxelisation at {self.voxel} m")
        tree = small_gicp.KdTree(tgt_pc, num_threads=nt)
        if self.registration_type == "gicp":
            small_gicp.estimate_covariances(tgt_pc, tree, num_neighbors=self.num_neighbors, num_threads=nt)
            small_gicp.estimate_covariances(src_pc, num_neighbors=self.num_neighbors, num_threads=nt)
        result = small_gicp.align(
            tgt_pc,
            src_pc,
            tree,
            init_T_target_source=T0,
            registration_type="GICP" if self.registration_type == "gicp" else "ICP",
            max_correspondence_distance=float(self.max_corr),
            num_threads=nt,
            max_iterations=int(self.max_iterations),
            rotation_epsilon=float(self.rotation_epsilon),
            translation_epsilon=float(self.translation_epsilon),
        )
        return np.array(result.T_target_source, dtype=np.float64)


#: (voxel m, max correspondence distance m) of :class:`MultiScaleGICP`'s stages, coarse to fine
MULTISCALE_STAGES: tuple[tuple[float, float], ...] = ((3.0, 15.0), (1.5, 6.0), (0.5, 2.0), (0.25, 1.0))
#: the stages of the ``--refine gicp`` polish: an estimate 1-2 m off, then standard GICP
REFINE_STAGES: tuple[tuple[float, float], ...] = ((1.0, 3.0), (0.25, 1.0))


@dataclass
class MultiScaleGICP:
    """Coarse-to-fine GICP: one :class:`SmallGICP` per stage, each started from the previous result.

    A stage ``(voxel, max_corr)`` downsamples both clouds at ``voxel`` and accepts
    correspondences up to ``max_corr``: the coarse stages (large voxels, large distances)
    capture motions far beyond single-scale GICP's 1 m reach, the fine ones restore its
    accuracy. The first stage starts from ``init`` (the identity by default).

    Args:
        stages: ``((voxel, max_corr), ...)`` in metres, coarse to fine; default
            :data:`MULTISCALE_STAGES` ((3, 15), (1.5, 6), (0.5, 2), (0.25, 1)).
        registration_type: ``"gicp"`` or ``"icp"`` (every stage).
        max_iterations: per stage, 50.
        num_neighbors, rotation_epsilon, translation_epsilon, num_threads: as :class:`SmallGICP`.
        name: label in reports, ``"gicp-multiscale"``.
    """

    stages: tuple[tuple[float, float], ...] = MULTISCALE_STAGES
    registration_type: str = "gicp"
    max_iterations: int = 50
    num_neighbors: int = 20
    rotation_epsilon: float = 1e-3
    translation_epsilon: float = 1e-3
    num_threads: int = 1
    name: str = "gicp-multiscale"
    uses_init: bool = field(default=True, init=False)

    def __post_init__(self) -> None:
        stages = tuple(tuple(float(x) for x in st) for st in self.stages)
        if not stages or any(len(st) != 2 for st in stages):
            raise ValueError(f"stages: expected one or more (voxel, max_corr) pairs, got {self.stages!r}")
        self.stages = stages
        self._stages = [
            SmallGICP(self.registration_type, voxel=v, max_corr=c, max_iterations=self.max_iterations,
                      num_neighbors=self.num_neighbors, rotation_epsilon=self.rotation_epsilon,
                      translation_epsilon=self.translation_epsilon, num_threads=self.num_threads)
            for v, c in stages
        ]

    def __call__(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None = None) -> np.ndarray:
        """(N, 3+) source, (M, 3+) target, optional (4, 4) init -> (4, 4) float64 source -> target."""
        T = check_init(init)
        for stage in self._stages:
            T = stage(source, target, T)
        return T


class Refined:
    """A method's estimate polished by a refiner started from it: ``refiner(s, t, method(s, t, init))``.

    The deployed combination of a learned network and GICP: the network gives a global
    estimate from the identity, GICP (:func:`make_refiner`) makes it exact when it is
    within its reach. ``init`` goes to ``method``; ``uses_init`` is ``method``'s.

    Args:
        method: any harness method (``method(source, target, init=None) -> (4, 4)``).
        refiner: a method that uses an initial guess (a :class:`SmallGICP`, :class:`MultiScaleGICP`).
        name: label in reports; default ``"<method> + <refiner>"``.
    """

    def __init__(self, method: Any, refiner: Any, name: str | None = None) -> None:
        self.method = method
        self.refiner = refiner
        self.uses_init = bool(getattr(method, "uses_init", False))
        self.name = name or f"{_name(method)} + {_name(refiner)}"

    def refine(self, source: np.ndarray, target: np.ndarray, estimate: np.ndarray) -> np.ndarray:
        """The refiner from a (4, 4) ``estimate`` of the method -> (4, 4) float64."""
        T = np.asarray(estimate, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            # nothing to polish: the method's failure stays a failure
            return T
        return np.asarray(self.refiner(source, target, T), dtype=np.float64)

    def __call__(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None = None) -> np.ndarray:
        """(N, 3+) source, (M, 3+) target, optional (4, 4) init -> (4, 4) float64 source -> target."""
        return self.refine(source, target, self.method(source, target, init))

    def estimate(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None = None) -> Estimate:
        """The polished pose scored by :func:`score_pose` (the confidence of the pose returned)."""
        return score_pose(source, target, self(source, target, init))


def _name(method: Any) -> str:
    return str(getattr(method, "name", None) or getattr(method, "__name__", None) or type(method).__name__)


def import_kiss_icp() -> Any:
    """``kiss_icp``, or an ImportError that says how to install it."""
    try:
        import kiss_icp
        import kiss_icp.kiss_icp  # noqa: F401
    except ImportError as exc:
        raise ImportError(
            "the kiss-icp method needs KISS-ICP, an optional dependency: pip install kiss-icp "
            "(or pip install 'lidarreg[kiss]')"
        ) from exc
    return kiss_icp


def kiss_config(max_range: float = 100.0, min_range: float = 0.0, voxel_size: float | None = None,
                deskew: bool = False, num_threads: int = 1) -> Any:
    """A ``KISSConfig`` with KISS-ICP's defaults (voxel = max_range / 100) and no deskewing."""
    import_kiss_icp()
    from kiss_icp.config import KISSConfig

    cfg = KISSConfig()
    cfg.data.max_range = float(max_range)
    cfg.data.min_range = float(min_range)
    cfg.data.deskew = bool(deskew)
    cfg.mapping.voxel_size = float(max_range) / 100.0 if voxel_size is None else float(voxel_size)
    cfg.registration.max_num_threads = int(num_threads)
    return cfg


@dataclass
class KissICPRegistration:
    """KISS-ICP's registration, used on one pair: the target is the voxel map, the source is aligned to it.

    What KISS-ICP does for a new scan, with the target as the whole local map: both
    clouds are cropped to ``[min_range, max_range]`` (3D range) by KISS-ICP's
    preprocessor, the target is downsampled at ``voxel / 2`` into a voxel hash map
    (``voxel``, at most 20 points per voxel), the source at ``voxel / 2`` then
    ``1.5 voxel``; point-to-point ICP with a Geman-McClure kernel ``sigma`` and
    correspondences up to ``3 sigma`` (``sigma`` = KISS-ICP's initial adaptive threshold,
    2 m, since a single pair has no motion history) runs from ``init``, up to 500
    iterations, convergence at 1e-4. No deskewing (scans carry no per-point times).

    Args:
        max_range, min_range: metres (100, 0: KISS-ICP's defaults).
        voxel: map voxel (m); ``None``: ``max_range / 100`` (1 m), KISS-ICP's default.
        sigma: kernel / threshold (m), 2.0.
        num_threads: 1.
    """

    max_range: float = 100.0
    min_range: float = 0.0
    voxel: float | None = None
    sigma: float = 2.0
    num_threads: int = 1
    name: str = field(default="kiss-icp", init=False)
    uses_init: bool = field(default=True, init=False)

    def __post_init__(self) -> None:
        import_kiss_icp()
        self._config = kiss_config(self.max_range, self.min_range, self.voxel, num_threads=self.num_threads)

    def __call__(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None = None) -> np.ndarray:
        from kiss_icp.mapping import get_voxel_hash_map
        from kiss_icp.preprocess import get_preprocessor
        from kiss_icp.registration import get_registration
        from kiss_icp.voxelization import voxel_down_sample

        src = xyz64("source", source)
        tgt = xyz64("target", target)
        T0 = check_init(init)
        cfg = self._config
        v = float(cfg.mapping.voxel_size)
        pre = get_preprocessor(cfg)
        none = np.zeros(0)
        tgt = pre.preprocess(tgt, none, np.eye(4))
        src = pre.preprocess(src, none, np.eye(4))
        if len(tgt) == 0 or len(src) == 0:
            raise ValueError(f"no points within [{cfg.data.min_range}, {cfg.data.max_range}] m")
        local_map = get_voxel_hash_map(cfg)
        local_map.update(voxel_down_sample(tgt, v * 0.5), np.eye(4))
        src_down = voxel_down_sample(voxel_down_sample(src, v * 0.5), v * 1.5)
        T = get_registration(cfg).align_points_to_map(
            points=src_down,
            voxel_map=local_map,
            initial_guess=T0,
            max_correspondance_distance=3.0 * self.sigma,
            kernel=self.sigma,
        )
        return np.array(T, dtype=np.float64)


class BEVSearchRegistration:
    """The BEV structure search of the bundled network alone, as a method: no learned weight.

    The source and the target are registered by the network's :class:`lidarreg.BEVPoseSearch`
    from the identity rotation (on every point of the scans), and the pose's confidence is
    computed on the scans projected by its :class:`lidarreg.RangeProjection`, exactly as the
    network's coarse pose is searched and its confidence computed (the network then adds its head's learned residual and,
    below its output level, the refiner); both modules and their settings come from the
    weights' own config (ground-levelled, the whole circle of yaws, for the bundled weights).
    Where the network's output differs from this method's, its learned layers did it (the
    head's yaw among them: the network's search lays its grid of yaws from it, this method's
    from zero, so on a pair whose placements are close the two can rank them apart).

    Args:
        weights: registered weights whose search to use (None: the bundled ones).
        model: or the network itself (a loaded RegFormer with ``coarse_search``), whose modules
            are shared, not copied.

    ``method(source (N, 3+), target (M, 3+), init=None) -> (4, 4)`` float64; an ``init`` moves
    the source first and is composed after (the search itself ignores a start).
    """

    name = "bev-search"
    uses_init = False

    def __init__(self, weights: str | None = None, *, model: Any = None) -> None:
        if model is None:
            from ..models.registry import load_pretrained

            model = load_pretrained(weights)
        net = model
        search = getattr(net, "coarse_search", None)
        projection = getattr(net, "projection", None)
        if search is None or projection is None:
            raise ValueError(f"the weights {weights or 'bundled'} have no BEV search (coarse_pose='bev_search')")
        self.projection, self.search = projection, search
        self.confidence = getattr(net, "confidence", None)

    def estimate(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None = None) -> Estimate:
        """The searched pose (every point) and its confidence (the projected scans, as the network's)."""
        import torch

        from ..geometry import quat_identity, se3_from_qt

        src, tgt = xyz64("source", source).astype(np.float32), xyz64("target", target).astype(np.float32)
        T0 = None if init is None else check_init(init)
        if T0 is not None:
            src = (src.astype(np.float64) @ T0[:3, :3].T + T0[:3, 3]).astype(np.float32)
        from ..layers.bev_search import pad_clouds

        with torch.inference_mode():
            s_img = self.projection([torch.from_numpy(src)])
            t_img = self.projection([torch.from_numpy(tgt)])
            s_xyz, s_mask = s_img.xyz.flatten(1, 2), s_img.mask.flatten(1)
            t_xyz, t_mask = t_img.xyz.flatten(1, 2), t_img.mask.flatten(1)
            # the search reads every point of the scans, as the network's; the confidence the images
            q, t, _ = self.search(*pad_clouds([src]), *pad_clouds([tgt]), quat_identity(1))
            T = se3_from_qt(q, t)
            if self.confidence is None:
                out = score_pose(src, tgt, T[0].double().numpy())
                conf, accepted = out.confidence, out.accepted
            else:
                c = self.confidence(s_xyz, s_mask, t_xyz, t_mask, T)
                conf, accepted = float(c[0]), bool(self.confidence.accept(c)[0])
        T = T[0].double().numpy()
        if T0 is not None:
            T = T @ T0
        return Estimate(T, conf, accepted)

    def __call__(self, source: np.ndarray, target: np.ndarray, init: np.ndarray | None = None) -> np.ndarray:
        """(N, 3+) source, (M, 3+) target, optional (4, 4) init -> (4, 4) float64 source -> target."""
        return self.estimate(source, target, init).transform


#: the classical methods by name
BASELINES = ("gicp", "icp", "gicp-multiscale", "kiss-icp", "bev-search")
#: other spellings of the names of :data:`BASELINES`
_ALIASES = {"kiss_icp": "kiss-icp", "kissicp": "kiss-icp", "gicp_multiscale": "gicp-multiscale",
            "multiscale-gicp": "gicp-multiscale", "bev_search": "bev-search"}
#: the refiners of :func:`make_refiner` (``--refine``)
REFINERS = ("gicp",)


def baseline_name(name: Any) -> str | None:
    """The name in :data:`BASELINES` of ``name`` or one of its other spellings; ``None`` if not a baseline."""
    if not isinstance(name, str):
        return None
    name = _ALIASES.get(name, name)
    return name if name in BASELINES else None


def make_baseline(name: str, **kwargs: Any) -> RegistrationMethod:
    """A classical method by name: ``"gicp"``, ``"icp"``, ``"gicp-multiscale"``, ``"kiss-icp"`` or
    ``"bev-search"`` (keyword arguments go to its class)."""
    canonical = baseline_name(name)
    if canonical in ("gicp", "icp"):
        return SmallGICP(canonical, **kwargs)
    if canonical == "gicp-multiscale":
        return MultiScaleGICP(**kwargs)
    if canonical == "kiss-icp":
        return KissICPRegistration(**kwargs)
    if canonical == "bev-search":
        return BEVSearchRegistration(**kwargs)
    raise ValueError(f"unknown baseline {name!r}; expected one of {', '.join(BASELINES)}")


def make_refiner(name: str, **kwargs: Any) -> RegistrationMethod:
    """The refiner of ``--refine NAME``: ``"gicp"``, GICP in the :data:`REFINE_STAGES` ((1 m voxel,
    3 m correspondences), then (0.25 m, 1 m)), started from an estimate that may be 1-2 m off.

    Keyword arguments go to :class:`MultiScaleGICP`.
    """
    if name == "gicp":
        return MultiScaleGICP(**{"stages": REFINE_STAGES, "name": "gicp", **kwargs})
    raise ValueError(f"unknown refiner {name!r}; expected none or one of {', '.join(REFINERS)}")
