"""Properties of the bundled (trained) network on the real KITTI scans of ../shared/data.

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
BARS = {"inverse_rte": 0.3, "inverse_rre": 0.5}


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
