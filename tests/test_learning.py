"""The network learns: RegFormer++ overfits two fixed simulated pairs to centimetres.

A tiny sensor (16 x 256; the simulator casts exactly that grid) and one block per stage keep
a training step at about 0.13 s on one CPU core. The two fixed pairs come from two simulated
drives, 5 frames apart: one forward (5.6 m), one in reverse (3.6 m the other way), so no
constant pose and no network blind to its inputs can fit both; the translation has to come
from the scans.

The bar can be missed: the sabotage tests train the same network in exactly the same way
with one thing broken -- the ground truth in the wrong direction (``T^-1``: a flipped sign,
the target frame taken for the source frame), or the gradient of the pose heads'
translations cut -- and check that the same bar is then missed, by metres. The cut-gradient
one is ``slow`` (it repeats the whole training; ``python -m pytest -m slow`` runs it).
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import pytest
import torch

import lidarreg
import recipes
from lidarreg.geometry import rre_deg, rte
from lidarreg.data.sim import LidarModel, SimulatedPairs

#: the simulator's beams: 16 lasers evenly over +2 .. -24 degrees (an HDL-64-like field of
#: view), 256 firings per revolution
ELEVATIONS = tuple(float(e) for e in np.round(np.linspace(2.0, -24.0, 16), 4))
LIDAR = LidarModel("learning16", ELEVATIONS, 256, 80.0)
#: the matching projection: one elevation bin per beam, each beam in the middle of its bin
_HALF = (ELEVATIONS[0] - ELEVATIONS[-1]) / (len(ELEVATIONS) - 1) / 2
SENSOR = lidarreg.Sensor(16, 256, ELEVATIONS[0] + _HALF, ELEVATIONS[-1] - _HALF, 80.0, rows="elevation",
                         name="learning16")
#: RegFormer++ as the recipe composes it, with one block per stage and a short Sinkhorn
MODEL = dict(drop_path=0.0, depths=(1, 1, 1), bat_depth=1, ot_iters=10)
STEPS, LR = 150, 2e-3
RTE_BAR, RRE_BAR = 0.05, 0.2  # metres, degrees: every pair must meet both


def simulated_pairs() -> SimulatedPairs:
    """Two drives (one pair each), the source and target 5 frames apart, static scenes."""
    return SimulatedPairs(LIDAR, frame_gap=5, seed=0, length=2, pairs_per_world=1, stride=40, dynamic=False)


@pytest.fixture(scope="module")
def pairs():
    """(source clouds, target clouds, (2, 4, 4) T source -> target): drive 0 forward, drive 1 reversed."""
    data = simulated_pairs()
    s0, t0, T0 = data[0]
    s1, t1, T1 = data[1]
    return [s0, t1], [t0, s1], torch.stack([T0, torch.linalg.inv(T1.double()).float()])


@contextmanager
def one_thread():
    """Train on one thread: the same arithmetic on any machine, and no thread of two waiting
    for a core that others hold (on two busy cores two threads were ~8x slower)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def train(pairs, *, supervise=None, cut_translation: bool = False, steps: int = STEPS):
    """Train a fresh RegFormer++ on the fixed pairs; returns its final (B, 4, 4) transforms.

    Adam with a one-cycle learning rate, the model's own loss against ``supervise``
    (default: the true T). ``cut_translation`` detaches the translation that every
    :class:`lidarreg.PoseHead` returns (the initial head and the three refinement heads).
    """
    src, tgt, T = pairs
    torch.manual_seed(0)
    model = recipes.create_model("regformer_pp_kitti", sensor=SENSOR, **MODEL)
    if cut_translation:
        heads = [m for m in model.modules() if isinstance(m, lidarreg.PoseHead)]
        assert len(heads) == 4, "the cut must reach the initial pose head and the three refinement heads"
        for head in heads:
            head.register_forward_hook(lambda module, args, out: (out[0], out[1].detach(), *out[2:]))
    optimizer = torch.optim.Adam(model.parameters(), lr=LR)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=LR, total_steps=steps, pct_start=0.15)
    source, target = model.project(src), model.project(tgt)  # the same range images every step
    T_sup = T if supervise is None else supervise
    losses = []
    with one_thread():
        for _ in range(steps):
            loss = model.loss(model(source, target), T_sup).total
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            schedule.step()
            losses.append(float(loss.detach()))
        model.eval()
        with torch.no_grad():
            est = model(source, target).transform
    assert np.isfinite(losses).all() and losses[-1] < losses[0]
    return est


def errors(est, T):
    """(RTE in metres, RRE in degrees) per pair, float64."""
    est, T = est.double(), T.double()
    return rte(est[:, :3, 3], T[:, :3, 3]), rre_deg(est[:, :3, :3], T[:, :3, :3])


def meets_bar(est, T) -> bool:
    e_t, e_r = errors(est, T)
    return bool((e_t < RTE_BAR).all() and (e_r < RRE_BAR).all())


def _cm(e_t) -> list[float]:
    return [round(v, 2) for v in (100 * e_t).tolist()]


def test_fixed_pairs_need_the_scans(pairs):
    """A few metres apart, opposite ways: neither the identity nor any constant pose meets the bar."""
    src, tgt, T = pairs
    assert len(src) == len(tgt) == len(T) == 2
    assert all(len(c) > 2000 for c in src + tgt)
    t = T[:, :3, 3].double()
    dist = t.norm(dim=1)
    assert ((dist > 3.0) & (dist < 7.0)).all(), dist
    assert float(t[0, 0]) < -3.0 and float(t[1, 0]) > 3.0  # forward, then reverse (x is forward)
    # a constant translation is at least half their distance from one of them
    assert float((t[0] - t[1]).norm()) / 2 > 4.0
    assert not meets_bar(torch.eye(4).expand(2, 4, 4), T)
    # deterministic: simulating again gives the same bytes
    s0, t0, T0 = simulated_pairs()[0]
    assert torch.equal(s0, src[0]) and torch.equal(t0, tgt[0]) and torch.equal(T0, T[0])


def test_overfits_fixed_pairs(pairs):
    _, _, T = pairs
    est = train(pairs)
    e_t, e_r = errors(est, T)
    print(f"RTE cm {_cm(e_t)}, RRE deg {[round(v, 3) for v in e_r.tolist()]}")
    assert (e_t < RTE_BAR).all(), f"RTE {_cm(e_t)} cm"
    assert (e_r < RRE_BAR).all(), f"RRE {e_r.tolist()} deg"


def test_flipped_ground_truth_misses_the_bar(pairs):
    """Supervised with T^-1 (the wrong direction, or frame), the same training fits T^-1,
    so against T it misses the bar by about twice the motion."""
    _, _, T = pairs
    T_inv = torch.linalg.inv(T.double()).float()
    est = train(pairs, supervise=T_inv)
    e_t, e_r = errors(est, T)
    print(f"against T: RTE cm {_cm(e_t)}, RRE deg {[round(v, 3) for v in e_r.tolist()]}; "
          f"against T^-1: RTE cm {_cm(errors(est, T_inv)[0])}")
    assert not meets_bar(est, T)
    assert (e_t > 1.5 * T[:, :3, 3].double().norm(dim=1)).all(), _cm(e_t)
    assert meets_bar(est, T_inv)  # it did learn: the flip alone makes it fail


@pytest.mark.slow
def test_cut_translation_gradient_misses_the_bar(pairs):
    """With the pose heads' translations detached the translation never leaves zero."""
    _, _, T = pairs
    est = train(pairs, cut_translation=True)
    e_t, e_r = errors(est, T)
    print(f"RTE cm {_cm(e_t)}, RRE deg {[round(v, 3) for v in e_r.tolist()]}")
    assert not meets_bar(est, T)
    assert (e_t > 0.9 * T[:, :3, 3].double().norm(dim=1)).all(), _cm(e_t)
