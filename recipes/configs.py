"""Typed configuration of the RegFormer family of networks.

One frozen dataclass, :class:`RegFormerConfig`, describes every network the recipes
build: RegFormer, RegFormer++ and the ablation variants differ only in its fields. It
is what a checkpoint stores, and :meth:`RegFormerConfig.override` checks every override
(unknown keys are an error that lists the valid ones; values are type-checked).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Optional, Union

from lidarreg.sensors import Sensor, get_sensor

__all__ = ["RegFormerConfig"]


@dataclass(frozen=True)
class RegFormerConfig:
    """Everything that defines a RegFormer / RegFormer++ network.

    Defaults are RegFormer++ on KITTI (Tables 1-2 of the paper; the reference code where
    the paper is silent).
    """

    # --- input (Sec. 3.2)
    sensor: Union[str, Sensor] = "hdl64"
    """Sensor preset name or a :class:`lidarreg.Sensor` (image size, field of view)."""
    rows: Optional[str] = None
    """Row mode of the projection: None (the sensor's preference), "elevation" or "ring"."""
    # --- feature extraction (Sec. 3.3-3.4, Table 1)
    backbone: str = "point_swin"
    """Backbone by name (``lidarreg.list_backbones()``): point_swin, range_cnn, pointnet2,
    point_transformer (Table 10), or one registered with ``@lidarreg.register_backbone``."""
    backbone_kwargs: dict[str, Any] = field(default_factory=dict, hash=False)
    """Settings of the backbone, passed to its builder (checked against its signature). The
    Point Swin backbone takes its paper settings from the fields below (``embed_*``, ``depths``,
    ``heads``, ``coarse_grid``, ...); ``backbone_kwargs`` adds the others. Those fields, changed
    for another backbone, are an error naming them."""
    embed_kernel: tuple[int, int] = (9, 15)
    embed_k: int = 32
    embed_max_dist: float = 0.75
    embed_mlp: tuple[int, ...] = (8, 8, 16)
    depths: tuple[int, int, int] = (2, 2, 6)
    heads: tuple[int, int, int] = (2, 4, 8)
    window_size: int = 4
    mlp_ratio: float = 4.0
    drop_path: float = 0.1
    use_mask: bool = True
    """The projection mask (False: Table 10 (a))."""
    coarse_grid: tuple[int, int] = (4, 28)
    """Target token grid of level 3 (Point Swin backbone): a parameter-free pooling adapts to
    the sensor so that the all-to-all gathering sees K = 112 tokens (Table 2) whatever the
    image size."""
    # --- association (Sec. 3.5, Tables 1-2)
    association: str = "bat"
    """Association by name (``lidarreg.list_associations()``): bat, pwclo_cost_volume,
    3dflow_cost_volume (Table 11), or one registered with ``@lidarreg.register_association``."""
    association_kwargs: dict[str, Any] = field(default_factory=dict, hash=False)
    """Settings of the association, passed to its builder with ``dim`` (checked against its
    signature); BAT takes its paper settings from the ``bat_*`` fields and those below, which,
    changed for another association, are an error naming them."""
    bat_depth: int = 6
    bat_heads: int = 8
    use_cross_attention: bool = True
    """Cross attention in BAT (False: Table 11 (a))."""
    all_to_all_k: Optional[int] = None
    """None: every target token (the paper); an int: only the k nearest (Table 11 (b))."""
    neighbor_k: int = 8
    # --- feature-transformed optimal transport (Sec. 3.6, Table 12)
    feature_ot: bool = True
    """RegFormer++'s FeatureOT (False: RegFormer, which regresses the pose from FE)."""
    ot_sf: bool = True
    ot_fe_trans: bool = True
    ot_eps: float = 0.03
    ot_iters: int = 50
    # --- pose estimation and refinement (Sec. 3.7, Table 2)
    pose_head: str = "regression"
    """Initial pose at level 3: ``regression`` (the paper's PoseHead, Eq. 13-15) or ``procrustes``
    (a weighted Procrustes solve on the soft correspondences of the transport plan,
    :class:`lidarreg.ProcrustesPoseHead`; not in the paper, docs/procrustes.md)."""
    coarse_pose: str = "head"
    """Where the level-3 pose comes from: ``head`` (the pose head alone, the paper) or
    ``bev_search`` (the head's rotation with its yaw corrected, and the translation, by a
    bird's-eye-view structure-map search, :class:`lidarreg.BEVPoseSearch`, plus the head's
    translation as a learned residual; not in the paper, docs/bev_search.md)."""
    bev_cell: float = 1.0
    bev_extent: float = 40.0
    bev_max_shift: float = 16.0
    bev_yaw_range_deg: float = 180.0
    """Yaw searched within this of the head's (180: the whole circle; the head's yaw then only
    sets where the grid of yaws falls, its candidates being that yaw plus whole steps)."""
    bev_yaw_step_deg: float = 1.5
    bev_yaw_origin: str = "given"
    """With the whole circle, where the grid of yaws starts: ``given`` (the head's yaw) or ``zero``
    (the searched pose of a levelled pair then does not depend on the head; ``BEVPoseSearch(yaw_origin=...)``)."""
    bev_min_height: float = 0.3
    bev_tilt: str = "ground"
    """Roll, pitch and height of the search's pose: ``ground`` (from the two scans' ground planes)
    or ``given`` (the head's roll and pitch, zero height)."""
    bev_far_shift: float = 40.0
    """A second, far search up to this many metres (x, y) for the pairs whose first search
    (``bev_max_shift``) is unsure (0: none; ``BEVPoseSearch(far_shift=...)``)."""
    bev_far_cell: float = 2.0
    bev_far_extent: float = 60.0
    bev_retry_below: float = 0.5
    """The far search runs where the first search's overlap per structure cell of the smaller map is below this."""
    bev_retry_confidence: float = 0.0
    """With ``bev_far_judge = "confidence"``, the far search also runs where the confidence of the
    first search's pose is below this (0: by ``bev_retry_below`` alone; ``BEVPoseSearch(retry_confidence=...)``)."""
    bev_far_candidates: int = 6
    bev_far_free_candidates: int = 0
    """The far search also refines this many placements ranked by their overlap less
    ``bev_far_free_weight`` times the source structure laid in the target's seen free space
    (0: none; ``BEVPoseSearch(far_free_candidates=...)``)."""
    bev_far_free_weight: float = 0.25
    bev_far_judge: str = "overlap"
    """How the far search chooses among its candidates and the first search's result:
    ``overlap`` (the most structure laid onto itself), ``confidence`` (the best-scored by the
    network's :class:`lidarreg.layers.confidence.PoseConfidence`: the placement without a rival;
    ``BEVPoseSearch(judge=...)``) or ``free_space`` (the confidence decides the retry, and
    :class:`lidarreg.layers.free_space.FreeSpaceCheck` chooses where the confidence doubts every
    candidate, ``bev_pick_below``: the placement that puts the least structure where the target
    saw free space; ``BEVPoseSearch(pick=...)``)."""
    bev_pick_below: float = 1.0
    """With ``bev_far_judge = "free_space"``: the free-space check chooses among the candidates of
    the pairs whose best candidate the confidence scores below this (1: every pair), the
    confidence among the others (``BEVPoseSearch(pick_below=...)``)."""
    bev_free_space_prior: float = 1.0
    """The free-space check's prior, cells added to its score's denominator
    (``FreeSpaceCheck(prior=...)``)."""
    bev_free_space_both_ways: bool = True
    """The free-space check also moves the target onto the source by the inverse pose
    (``FreeSpaceCheck(both_ways=...)``; False: the moved source against the target's free space)."""
    bev_free_space_score: str = "ratio"
    """The free-space check's score: ``ratio`` (overlap over overlap, violations and prior) or
    ``margin`` (overlap less ``bev_free_space_weight`` times the structure laid in seen free space;
    ``FreeSpaceCheck(score=..., free_weight=...)``)."""
    bev_free_space_weight: float = 0.5
    """The weight of the structure laid in seen free space in the ``margin`` score."""
    bev_free_space_extent: float | None = None
    """Half side of the free-space check's maps (m; ``FreeSpaceCheck(extent=...)``; None:
    ``bev_extent``). The far search's extent, ``bev_far_extent``, lets it see the structure of
    pairs tens of metres apart that lies beyond ``bev_extent`` of the target's sensor."""
    head_mlp: tuple[int, ...] = (128, 64)
    refine_windows: tuple[tuple[int, int], ...] = ((11, 41), (7, 25), (5, 15))
    refine_k_target: tuple[int, ...] = (10, 6, 6)
    refine_detach_pose: bool = False
    refine_residual: str = "regression"
    """How each refinement level reads its residual pose: ``regression`` (the paper's pose
    head) or ``procrustes`` (a weighted Procrustes solve on the cost volume's soft
    correspondences; ``PWCPoseRefiner(residual=...)``, docs/refinement.md)."""
    refine_match_radius: Optional[tuple[float, float, float]] = None
    """Procrustes residual: target neighbours farther than this from a warped point (metres, levels
    0, 1, 2) take no part in its match (None: no bound)."""
    refine_match_tangent: float = 1.0
    """Procrustes residual: the initial in-plane gain of the matches (1: point-to-point, near 0:
    point-to-plane; docs/refinement.md)."""
    refine_solver: str = "kabsch"
    """Procrustes residual: ``kabsch`` (weighted Procrustes on the matches) or ``point_to_plane``
    (one damped Gauss-Newton step on the matches' planes; docs/refinement.md)."""
    refine_robust_scale: Optional[tuple[float, float, float]] = None
    """Procrustes residual: initial scale (metres, levels 0, 1, 2) of the robust weights on the
    matches' distances to their planes (None: none)."""
    refine_area_range: Optional[tuple[float, float, float]] = None
    """Procrustes residual: weigh each match by the surface its pixel covers, ``min(r,
    area_range)^2`` of its range ``r`` (metres, levels 0, 1, 2; None: pixels count alike)."""
    refine_planes: str = "neighbours"
    """Procrustes residual: the matches' planes from the target ``neighbours`` at each level, or
    fitted to the dense ``input`` image the target level was sampled from."""
    refine_source_keep: tuple[int, int, int] = (1, 1, 1)
    """Levels 0, 1, 2: the refiner's cost volume, set upconvs and head run on one source pixel in
    this many, on a diagonal lattice (1: all; ``PWCPoseRefiner(source_keep=...)``). A speed
    setting: the cost of a level is about proportional to its source pixels. Not in the paper."""
    refine_max_step: Optional[tuple[float, float]] = None
    """Inference only: a level's residual that moves the pose more than this many metres or
    degrees is not applied (``PWCPoseRefiner(max_step=...)``, a trust region; None: every
    residual is applied). Not in the paper."""
    refine_start_noise: tuple[float, float] = (0.0, 0.0)
    """Training only: the refiner starts from the coarse pose moved by a random offset of up to
    this many metres (x, y; a quarter of it in z) and degrees (yaw; a third of it in roll and
    pitch), so that it learns to correct what a good coarse pose (the BEV search's) leaves
    (the level-3 loss keeps the unperturbed pose). Not in the paper."""
    output_level: int = 0
    """Which level's pose is ``output.transform`` (Table 9: 3, 2, 1 or 0)."""
    refine_fallback_margin: Optional[float] = None
    """Inference only: where the confidence (:class:`lidarreg.layers.confidence.PoseConfidence`)
    of the coarse pose (level 3: the search's, with networks that search) beats that of the
    ``output_level`` pose by more than this, ``output.transform`` is the coarse pose (None:
    never). A guard against a refinement that moves a pose off the structure it laid onto
    the target (docs/refinement.md). Not in the paper."""
    # --- loss (Sec. 3.8)
    loss_alpha: tuple[float, ...] = (0.2, 0.4, 0.8, 1.6)
    """Level weights, finest level first: the reference code gives 1.6 to the coarsest level
    (the paper's sentence lists the values without their order; docs/loss.md)."""
    loss_k_t: float = 0.0
    loss_k_r: float = -2.5
    loss_sign_invariant: bool = True
    """``L_rot = min(||q - q_gt||, ||q + q_gt||)`` (``q`` and ``-q`` are one rotation). The
    paper's Eq. 20 is not sign-invariant; with the refiner's composed quaternions a level
    whose residual crosses to ``w < 0`` is then stuck at the loss's maximum, where the
    gradient vanishes (docs/loss.md). False gives Eq. 20 as written."""
    # --- misc
    ops_backend: Optional[str] = None
    """Backend of the lidarreg_ops kernels (None: best available)."""
    description: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            _check_type(f.name, getattr(self, f.name), _hints()[f.name])
        get_sensor(self.sensor)  # validates names
        if self.output_level not in (0, 1, 2, 3):
            raise ValueError(f"output_level must be 0, 1, 2 or 3, got {self.output_level}")
        if len(self.loss_alpha) != 4:
            raise ValueError(f"loss_alpha needs one weight per level (4), got {self.loss_alpha}")
        if self.pose_head not in ("regression", "procrustes"):
            raise ValueError(f"pose_head must be 'regression' or 'procrustes', got {self.pose_head!r}")
        if self.refine_residual not in ("regression", "procrustes"):
            raise ValueError(f"refine_residual must be 'regression' or 'procrustes', got {self.refine_residual!r}")
        if self.refine_solver not in ("kabsch", "point_to_plane"):
            raise ValueError(f"refine_solver must be 'kabsch' or 'point_to_plane', got {self.refine_solver!r}")
        if self.refine_planes not in ("neighbours", "input"):
            raise ValueError(f"refine_planes must be 'neighbours' or 'input', got {self.refine_planes!r}")
        if self.coarse_pose not in ("head", "bev_search"):
            raise ValueError(f"coarse_pose must be 'head' or 'bev_search', got {self.coarse_pose!r}")
        if len(self.refine_start_noise) != 2 or min(self.refine_start_noise) < 0:
            raise ValueError(f"refine_start_noise must be (metres, degrees) >= 0, got {self.refine_start_noise!r}")
        if self.bev_yaw_origin not in ("given", "zero"):
            raise ValueError(f"bev_yaw_origin must be 'given' or 'zero', got {self.bev_yaw_origin!r}")
        if self.bev_tilt not in ("ground", "given"):
            raise ValueError(f"bev_tilt must be 'ground' or 'given', got {self.bev_tilt!r}")
        if self.refine_fallback_margin is not None and not (0.0 <= self.refine_fallback_margin <= 1.0):
            raise ValueError(f"refine_fallback_margin must be None or in [0, 1], got {self.refine_fallback_margin!r}")
        if self.bev_far_judge not in ("overlap", "confidence", "free_space"):
            raise ValueError(f"bev_far_judge must be 'overlap', 'confidence' or 'free_space', got {self.bev_far_judge!r}")
        if self.bev_free_space_score not in ("ratio", "margin") or self.bev_free_space_weight < 0:
            raise ValueError(f"bev_free_space_score must be 'ratio' or 'margin' and bev_free_space_weight >= 0, got "
                             f"{self.bev_free_space_score!r}, {self.bev_free_space_weight!r}")
        if self.bev_free_space_extent is not None and not self.bev_free_space_extent > 0:
            raise ValueError(f"bev_free_space_extent must be None or positive, got {self.bev_free_space_extent!r}")
        if not 0.0 <= self.bev_pick_below <= 1.0 or not self.bev_free_space_prior > 0:
            raise ValueError(f"bev_pick_below must be in [0, 1] and bev_free_space_prior positive, got "
                             f"{self.bev_pick_below!r}, {self.bev_free_space_prior!r}")
        if self.bev_retry_confidence and self.bev_far_judge == "overlap":
            raise ValueError(f"bev_retry_confidence={self.bev_retry_confidence} needs bev_far_judge='confidence' or "
                             f"'free_space' (the confidence scores the first search's pose), got {self.bev_far_judge!r}")
        if self.rows not in (None, "elevation", "ring"):
            raise ValueError(f"rows must be None, 'elevation' or 'ring', got {self.rows!r}")
        for name in ("backbone_kwargs", "association_kwargs"):
            object.__setattr__(self, name, _settings(name, getattr(self, name)))
        from .parts import check_parts  # the part registries (imported here: they import torch)

        check_parts(self)

    @property
    def sensor_model(self) -> Sensor:
        """The :class:`lidarreg.Sensor` (presets resolved)."""
        return get_sensor(self.sensor)

    @property
    def coarse_pool(self) -> tuple[int, int]:
        """Parameter-free pooling after the last merge (1 x 2) that brings level 3 to
        ``coarse_grid``: (1, 1) for 64 x 1792 (4 x 28 already), (2, 2) for 128 x 3584. The
        weights do not depend on it, so one model runs on any sensor size."""
        s = self.sensor_model
        h2, w2 = -(-s.height // 16), -(-s.width // 32)
        gh, gw = self.coarse_grid
        return (max(1, h2 // gh), max(1, (w2 // 2) // gw))

    @classmethod
    def keys(cls) -> list[str]:
        """The field names (the valid override keys)."""
        return [f.name for f in dataclasses.fields(cls)]

    def override(self, **overrides: Any) -> "RegFormerConfig":
        """A copy with some fields changed; unknown keys raise ``TypeError`` listing the valid ones."""
        unknown = sorted(set(overrides) - set(self.keys()))
        if unknown:
            raise TypeError(f"unknown config key(s) {', '.join(unknown)}; valid keys: {', '.join(self.keys())}")
        if isinstance(overrides.get("sensor"), dict):  # a mapping of Sensor fields (JSON, YAML)
            overrides = {**overrides, "sensor": _sensor_from_dict(overrides["sensor"])}
        values = {k: _coerce(v, _hints()[k]) for k, v in overrides.items()}
        return dataclasses.replace(self, **values)

    # ------------------------------------------------------------- serialisation
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (a Sensor becomes a dict)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = dataclasses.asdict(v) if isinstance(v, Sensor) else v
        return json.loads(json.dumps(out))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "RegFormerConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise ``TypeError``."""
        unknown = sorted(set(data) - set(cls.keys()))
        if unknown:
            raise TypeError(f"unknown config key(s) {', '.join(unknown)}; valid keys: {', '.join(cls.keys())}")
        values = {}
        for k, v in data.items():
            if k == "sensor" and isinstance(v, dict):
                v = _sensor_from_dict(v)
            values[k] = _coerce(v, _hints()[k])
        return cls(**values)


def _settings(name: str, value: dict[str, Any]) -> dict[str, Any]:
    """A part's settings as a checkpoint stores them: string keys, JSON values (lists as tuples)."""
    def plain(v: Any, where: str) -> Any:
        if isinstance(v, (list, tuple)):
            return tuple(plain(x, f"{where}[{i}]") for i, x in enumerate(v))
        if isinstance(v, dict):
            return {str(k): plain(x, f"{where}.{k}") for k, x in v.items()}
        if v is None or isinstance(v, (bool, int, float, str)):
            return v
        raise TypeError(f"config key {where} must be a JSON value (a number, a string, a list or a mapping; a "
                        f"checkpoint stores it), got {v!r}")

    if any(not isinstance(k, str) for k in value):
        raise TypeError(f"config key {name!r} must map setting names (strings) to values, got {value!r}")
    return {k: plain(v, f"{name}.{k}") for k, v in value.items()}


def _sensor_from_dict(data: dict[str, Any]) -> Sensor:
    try:
        return Sensor(**data)
    except TypeError as exc:
        raise TypeError(f"config key 'sensor': {exc}") from None


@typing.no_type_check
def _hints() -> dict[str, Any]:
    global _HINTS
    if _HINTS is None:
        _HINTS = typing.get_type_hints(RegFormerConfig)
    return _HINTS


_HINTS: dict[str, Any] | None = None


def _coerce(value: Any, hint: Any) -> Any:
    """Lists (from JSON or users) become the tuples the hint asks for."""
    origin = typing.get_origin(hint)
    if origin in (Union, types.UnionType):
        for arg in typing.get_args(hint):
            if typing.get_origin(arg) is tuple and isinstance(value, (list, tuple)):
                return _coerce(value, arg)
        return value
    if origin is tuple and isinstance(value, (list, tuple)):
        args = typing.get_args(hint)
        inner = args[0] if len(args) == 2 and args[1] is Ellipsis else None
        if inner is not None:
            return tuple(_coerce(v, inner) for v in value)
        if len(args) == len(value):
            return tuple(_coerce(v, a) for v, a in zip(value, args))
        return tuple(value)
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def _matches(value: Any, hint: Any) -> bool:
    if hint is Any:
        return True
    origin = typing.get_origin(hint)
    if origin in (Union, types.UnionType):
        return any(_matches(value, a) for a in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if origin is dict:
        return isinstance(value, dict)
    if origin is tuple:
        if not isinstance(value, tuple):
            return False
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_matches(v, args[0]) for v in value)
        return len(args) == len(value) and all(_matches(v, a) for v, a in zip(value, args))
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, hint)


def _check_type(name: str, value: Any, hint: Any) -> None:
    if not _matches(value, hint):
        shown = getattr(hint, "__name__", None) or str(hint).replace("typing.", "")
        raise TypeError(f"config key {name!r} must be {shown}, got {value!r}")
