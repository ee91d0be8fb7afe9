"""The networks still compute what they computed: poses of fixed inputs against stored ones.

This guards speed work: an optimisation (a fused kernel, a reordered loop, a cheaper search)
must not change what the network computes. A small RegFormer++ (the recipe's architecture on
a 32 x 512 sensor) with deterministic weights registers two fixed synthetic pairs in eval
mode, and the poses of every level (``out.transforms``, levels 0..3) must match those stored
in ``tests/data/stored_outputs.npz``:

* ``regformer_pp_kitti`` with the reference ops (``ops_backend="reference"``) and with the
  default backend (the compiled kernels where they load);
* ``regformer_pp_kitti_bev``, whose coarse pose comes from the bird's-eye-view search.

Tolerances: 1e-5 on rotation-matrix entries and 1e-4 m on translations. Float32 reordering
passes by far: a relative perturbation of 1e-6 of every weight at once moves the poses by
about 1e-6 (rotation entries) and 7e-6 m, one of 1e-7 by 2e-7 and 1e-6 m, and two threads
instead of one change nothing. Real changes do not pass: ``ot_eps`` 0.030 -> 0.031 moves the
poses by 2e-4 and 7e-4 m (0.1 m with the BEV search), one neighbour fewer in the level-2 cost
volume by 7e-4 and 1.6e-3 m, ``embed_max_dist`` 0.75 -> 0.74 by 4e-3 and 2e-2 m.

The weights do not depend on how the modules are built or initialised: every parameter is
drawn from its own ``numpy.random.RandomState`` seeded by its name (:func:`deterministic_weights`),
with the pose heads' output layers scaled so that the poses are of the size of real ones
(rotations of 5-25 degrees, translations of 0.5-2 m). The clouds are a street canyon drawn from a fixed ``RandomState``
(:func:`synthetic_pairs`), not from the simulator, so a change of the simulator cannot fail
this test. A change of the parameters' names or shapes fails it with its own message (the
stored poses then belong to another network).

Regenerate the fixture only for a change that is meant to change the outputs, and say so in
the commit::

    python tests/test_stored_outputs.py --regenerate   # writes tests/data/stored_outputs.npz
    python tests/test_stored_outputs.py                # prints the deviations from it
"""

from __future__ import annotations

import argparse
import json
import sys
import zlib
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
if __name__ == "__main__":  # script mode: the repository root on the path
    sys.path.insert(0, str(ROOT))

import lidarreg  # noqa: E402
import recipes  # noqa: E402

FIXTURE = Path(__file__).resolve().parent / "data" / "stored_outputs.npz"
#: a small sensor: level 0 is 8 x 64, level 3 2 x 8 (the recipe's strides)
SENSOR = lidarreg.Sensor(32, 512, 3.0, -25.0, 80.0, rows="elevation", name="stored32x512")
#: name -> (recipe, config overrides); every case registers the same two pairs
CASES: dict[str, tuple[str, dict]] = {
    "regformer_pp_kitti-reference": ("regformer_pp_kitti", {"ops_backend": "reference"}),
    "regformer_pp_kitti-default": ("regformer_pp_kitti", {}),
    "regformer_pp_kitti_bev-default": ("regformer_pp_kitti_bev", {}),
}
ROT_ATOL, TRANS_ATOL = 1e-5, 1e-4  # rotation-matrix entries; metres
#: scales of the pose heads' output layers (quaternion, translation) on top of the generic draw
Q_SCALE, T_SCALE = 0.05, 0.3


# ------------------------------------------------------------------------------- inputs
def _pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    """World-from-sensor pose of a sensor 1.73 m above the ground."""
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [x, y, 1.73]
    return T


#: boxes of the street (centre x, centre y, length, width, height), metres
_BOXES = ((-12.0, -6.0, 4.2, 1.8, 1.5), (6.0, 5.5, 4.5, 1.9, 1.6), (18.0, -5.0, 2.0, 2.0, 3.0),
          (-25.0, 4.0, 6.0, 2.5, 2.8), (30.0, 0.0, 1.0, 1.0, 4.0))
#: world-from-sensor poses of the four scans: pairs (0 -> 1) and (2 -> 3)
_POSES = ((0.0, 0.0, 0.0), (1.5, 0.4, 4.0), (-0.5, 0.2, -2.0), (1.0, -0.6, 3.0))


def _street(rs: np.random.RandomState, n: int) -> np.ndarray:
    """(n', 3) surface samples of a street canyon: the ground, two facades 20 m apart, five boxes."""
    parts = []
    ground = rs.uniform([-45.0, -10.0], [45.0, 10.0], size=(n // 2, 2))
    parts.append(np.c_[ground, np.zeros(len(ground))])
    for side in (-1.0, 1.0):
        wall = rs.uniform([-45.0, 0.0], [45.0, 7.0], size=(n // 8, 2))
        parts.append(np.c_[wall[:, 0], np.full(len(wall), 10.0 * side), wall[:, 1]])
    for cx, cy, lx, ly, h in _BOXES:
        m = n // 40
        face = rs.randint(0, 5, m)
        u = rs.uniform(-0.5, 0.5, (m, 3))
        p = np.c_[cx + u[:, 0] * lx, cy + u[:, 1] * ly, (u[:, 2] + 0.5) * h]
        p[face == 0, 0], p[face == 1, 0] = cx - lx / 2, cx + lx / 2
        p[face == 2, 1], p[face == 3, 1] = cy - ly / 2, cy + ly / 2
        p[face == 4, 2] = h
        parts.append(p)
    return np.concatenate(parts)


def synthetic_pairs(n: int = 60000) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """Two pairs of (N, 3) float32 clouds of one street, each scan its own surface samples
    (+1 cm noise) in its sensor frame, and the (2, 4, 4) true source -> target poses."""
    rs = np.random.RandomState(0)
    poses = [_pose(*p) for p in _POSES]
    clouds = []
    for T in poses:
        w = _street(rs, n) - T[:3, 3]
        c, s = T[0, 0], T[1, 0]  # sensor frame = yaw^-1 (world - origin), written out (no BLAS)
        p = np.c_[c * w[:, 0] + s * w[:, 1], -s * w[:, 0] + c * w[:, 1], w[:, 2]]
        clouds.append((p + rs.normal(0.0, 0.01, p.shape)).astype(np.float32))
    truth = np.stack([np.linalg.inv(poses[1]) @ poses[0], np.linalg.inv(poses[3]) @ poses[2]])
    return [clouds[0], clouds[2]], [clouds[1], clouds[3]], truth


def input_summary(clouds: list[np.ndarray]) -> np.ndarray:
    """(len, 4) float64 per cloud: points and the sums of x, y, z (to tell a changed input apart)."""
    return np.array([[len(c), *c.astype(np.float64).sum(0)] for c in clouds])


# ------------------------------------------------------------------------------ network
def parameter_layout(model: torch.nn.Module) -> str:
    """``name:shape`` of every parameter, sorted: what the deterministic weights depend on."""
    return ";".join(f"{n}:{'x'.join(map(str, p.shape))}" for n, p in sorted(model.named_parameters()))


def deterministic_weights(model: torch.nn.Module) -> torch.nn.Module:
    """Overwrite every parameter with a draw of its own ``RandomState(crc32(name))``.

    Matrices and kernels: uniform with standard deviation ``1 / sqrt(fan_in)``; 1-D weights
    (norm gains) 1 +- 0.1, biases +- 0.05. The output layers of every :class:`lidarreg.PoseHead`
    are then scaled by ``Q_SCALE`` / ``T_SCALE`` and the quaternion bias set to the identity,
    so that the poses are of the size of real ones. The result depends on the parameters'
    names and shapes only, not on the order or code of the modules' initialisation.
    """
    with torch.no_grad():
        for name, p in model.named_parameters():
            rs = np.random.RandomState(zlib.crc32(name.encode()))
            if p.ndim >= 2:
                bound = np.sqrt(3.0 / np.prod(p.shape[1:]))
                value = rs.uniform(-bound, bound, tuple(p.shape))
            elif name.endswith("weight"):
                value = 1.0 + rs.uniform(-0.1, 0.1, tuple(p.shape))
            else:
                value = rs.uniform(-0.05, 0.05, tuple(p.shape))
            p.copy_(torch.from_numpy(value))
        for module in model.modules():
            if isinstance(module, lidarreg.PoseHead):
                module.fc_q.weight.mul_(Q_SCALE)
                module.fc_q.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]))
                module.fc_t.weight.mul_(T_SCALE)
    return model


def build(case: str) -> torch.nn.Module:
    """The network of a case in eval mode, with :func:`deterministic_weights`."""
    recipe, overrides = CASES[case]
    return deterministic_weights(recipes.create_model(recipe, sensor=SENSOR, **overrides)).eval()


@contextmanager
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def compute(case: str, pairs=None) -> tuple[np.ndarray, str]:
    """((4, B, 4, 4) float64 transforms of levels 0..3, parameter layout) of a case."""
    src, tgt, _ = synthetic_pairs() if pairs is None else pairs
    model = build(case)
    with one_thread(), torch.no_grad():
        out = model(src, tgt)
    return torch.stack(out.transforms).double().numpy(), parameter_layout(model)


def deviations(got: np.ndarray, stored: np.ndarray) -> tuple[float, float]:
    """(largest rotation-entry difference, largest translation difference in metres)."""
    return (float(np.abs(got[..., :3, :3] - stored[..., :3, :3]).max()),
            float(np.abs(got[..., :3, 3] - stored[..., :3, 3]).max()))


def regenerate(path: Path = FIXTURE) -> None:
    """Compute every case and write the fixture (poses, parameter layouts, input summary)."""
    pairs = synthetic_pairs()
    arrays: dict[str, np.ndarray] = {"inputs": input_summary(pairs[0] + pairs[1])}
    meta = {"sensor": f"{SENSOR.height}x{SENSOR.width}", "cases": {}, "torch": torch.__version__,
            "rot_atol": ROT_ATOL, "trans_atol": TRANS_ATOL}
    for case in CASES:
        transforms, layout = compute(case, pairs)
        arrays[f"{case}.transforms"] = transforms
        meta["cases"][case] = {"recipe": CASES[case][0], "overrides": CASES[case][1],
                               "layout_crc32": zlib.crc32(layout.encode())}
    arrays["meta"] = np.array(json.dumps(meta))
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)


def load_fixture(path: Path = FIXTURE) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, meta) of the stored fixture."""
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    return arrays, json.loads(str(arrays.pop("meta")))


# -------------------------------------------------------------------------------- tests
@pytest.fixture(scope="module")
def stored():
    if not FIXTURE.exists():
        pytest.fail(f"{FIXTURE.relative_to(ROOT)} is missing: python tests/test_stored_outputs.py --regenerate")
    return load_fixture()


@pytest.fixture(scope="module")
def pairs():
    return synthetic_pairs()


def test_inputs_are_the_stored_ones(stored, pairs):
    """The synthetic clouds are those the poses were stored for (else no pose test means anything)."""
    arrays, _ = stored
    np.testing.assert_allclose(input_summary(pairs[0] + pairs[1]), arrays["inputs"], rtol=1e-6, atol=1e-3,
                               err_msg="synthetic_pairs() changed: the stored poses belong to other inputs")


@pytest.mark.parametrize("case", list(CASES))
def test_poses_match_the_stored_ones(case, stored, pairs):
    arrays, meta = stored
    assert case in meta["cases"], f"no stored poses for {case}: regenerate the fixture"
    got, layout = compute(case, pairs)
    assert zlib.crc32(layout.encode()) == meta["cases"][case]["layout_crc32"], (
        f"{case}: the parameters' names or shapes changed, so the deterministic weights differ and the "
        "stored poses belong to another network; a speed change should keep the parameters (or this "
        "test must map them), a deliberate architecture change regenerates the fixture")
    want = arrays[f"{case}.transforms"]
    assert got.shape == want.shape
    for level in range(len(want)):
        rot, trans = deviations(got[level], want[level])
        assert rot <= ROT_ATOL and trans <= TRANS_ATOL, (
            f"{case}, level {level}: the poses moved by {rot:.2e} (rotation entries, tolerance {ROT_ATOL:g}) "
            f"and {trans:.2e} m (translation, tolerance {TRANS_ATOL:g} m): the network computes something else")


def test_stored_poses_are_not_trivial(stored):
    """Poses near the identity, equal levels or equal pairs would let a broken network pass."""
    arrays, _ = stored
    for case in CASES:
        T = arrays[f"{case}.transforms"]  # (levels, B, 4, 4)
        eye = np.eye(4)
        assert np.all(np.abs(T[..., :3, :3] - eye[:3, :3]).max((-1, -2)) > 1e-2), f"{case}: a rotation ~ identity"
        assert np.all(np.linalg.norm(T[..., :3, 3], axis=-1) > 0.1), f"{case}: a translation ~ 0"
        for a in range(len(T) - 1):  # every refinement level changes the pose
            assert deviations(T[a], T[a + 1])[1] > 10 * TRANS_ATOL, f"{case}: levels {a} and {a + 1} agree"
        assert deviations(T[:, 0], T[:, 1])[1] > 10 * TRANS_ATOL, f"{case}: both pairs got one pose"
        assert np.allclose(T[..., 3, :], [0.0, 0.0, 0.0, 1.0])


def test_backends_agree(stored):
    """The reference ops and the default backend give the same network (within the tolerance)."""
    arrays, _ = stored
    rot, trans = deviations(arrays["regformer_pp_kitti-reference.transforms"],
                            arrays["regformer_pp_kitti-default.transforms"])
    assert rot <= ROT_ATOL and trans <= TRANS_ATOL


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--regenerate", action="store_true", help=f"write {FIXTURE.relative_to(ROOT)}")
    args = ap.parse_args()
    if args.regenerate:
        regenerate()
        print(f"wrote {FIXTURE.relative_to(ROOT)} ({FIXTURE.stat().st_size:,} bytes)")
        return 0
    arrays, meta = load_fixture()
    pairs = synthetic_pairs()
    for case in CASES:
        got, _ = compute(case, pairs)
        rot, trans = deviations(got, arrays[f"{case}.transforms"])
        print(f"{case:32s} rotation {rot:.2e} (tol {ROT_ATOL:g})  translation {trans:.2e} m (tol {TRANS_ATOL:g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
