"""Properties of the bundled (trained) network: on the real KITTI scans of ../shared/data, and
what its refiner makes of a start off the true pose on simulated pairs.

They use the bundled weights, so they fail if the weights regress: each property must stay
within the value the weights' card recorded when they were bundled (plus a small margin for
float differences between machines), and within the bar of a registration network once the
card says the weights meet it.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import recipes

from .conftest import kitti_scan
from .realdata import PROPERTY_PAIRS, trained_properties

#: what a registering network must reach (the card's "properties_bars")
BARS = {"inverse_rte": 0.1, "inverse_rre": 0.2}


@pytest.fixture(scope="module")
def bundled():
    torch.manual_seed(0)
    return recipes.load_pretrained()


@pytest.fixture(scope="module")
def scans():
    frames = sorted({f for pair in PROPERTY_PAIRS for f in pair})
    return {f: kitti_scan(f) for f in frames}


@pytest.mark.real_data
def test_reference_ops_give_the_compiled_pose(bundled, scans):
    """The plain-PyTorch reference backend and the compiled kernels register alike."""
    ref = recipes.RegFormer(bundled.config.override(ops_backend="reference")).eval()
    ref.load_state_dict(bundled.state_dict())
    a, b = scans[0], scans[5]
    T_fast = bundled.register(a, b)
    T_ref = ref.register(a, b)
    assert np.abs(T_fast[:3, 3] - T_ref[:3, 3]).max() < 1e-3
    assert np.abs(T_fast[:3, :3] - T_ref[:3, :3]).max() < 1e-4


@pytest.mark.real_data
def test_inverse_consistency_and_yaw_equivariance(bundled, scans):
    card = recipes.pretrained_card()
    recorded = card.get("properties")
    assert recorded, "the card of the bundled weights records no properties (benchmarks/evaluate_bundled.py --bundle)"
    got = trained_properties(bundled.register, scans)
    for key in ("inverse_rte", "inverse_rre", "yaw_rte", "yaw_rre"):
        # the weights may not get worse than their card says (5 % + 2 cm / 0.05 deg for float noise)
        margin = 0.02 if key.endswith("rte") else 0.05
        assert got[key] <= 1.05 * recorded[key] + margin, (key, got[key], recorded[key])
    if card.get("evaluation", {}).get("bars", {}) and all(card["evaluation"]["bars"].values()):
        for key, bar in BARS.items():
            assert got[key] <= bar, (key, got[key], bar)


def test_the_refiner_corrects_a_start_off_the_true_pose(bundled):
    """Started 0.5 m and 1 deg off the true pose (the validation's ``inject_offset``), the bundled
    network's output level ends within 0.1 m / 0.25 deg of it on average over simulated pairs ten
    frames apart, in both orders (a drive of the card's seeds, not of the training or the
    validation)."""
    from lidarreg.geometry import se3_from_qt, se3_to_qt
    from lidarreg.evaluation.metrics import registration_errors
    from lidarreg.data.sim import Simulator
    from lidarreg.train.validation import offset_poses

    if bundled.config.output_level == 3:
        pytest.skip("the bundled network outputs its coarse pose: no refiner level runs")
    sim = Simulator(bundled.config.sensor, seed=1000)
    traj = sim.trajectory(26)
    scans = {f: sim.scan(f, traj) for f in (0, 10, 15, 25)}
    src, tgt, T = [], [], []
    for a, b in ((0, 10), (10, 0), (15, 25), (25, 15)):
        src.append(torch.from_numpy(np.ascontiguousarray(scans[a].points[:, :3])))
        tgt.append(torch.from_numpy(np.ascontiguousarray(scans[b].points[:, :3])))
        T.append(np.linalg.inv(scans[b].pose) @ scans[a].pose)
    T = np.stack(T)
    starts = offset_poses(T)  # 0.5 m and 1 deg off, the sign alternating
    with torch.no_grad():
        out = bundled(src, tgt, init_pose=se3_to_qt(torch.from_numpy(starts).float()))
    start_rte, start_rre = registration_errors(se3_from_qt(*out.poses[3]).double().numpy(), T)
    assert np.allclose(start_rte, 0.5, atol=1e-3) and np.allclose(start_rre, 1.0, atol=1e-3)
    rte, rre = registration_errors(out.transform.double().numpy(), T)
    assert rte.mean() <= 0.1 and rre.mean() <= 0.25, (rte, rre)
