"""The refiner learns to correct: started off the true pose, it ends near it.

A :class:`lidarreg.PWCPoseRefiner` (the bundled network's, ``residual="procrustes"``, with
narrower MLPs) is trained on two fixed simulated pairs whose start is moved from the true
pose by a random offset of up to 1 m and 2 degrees, drawn afresh every step. The sensor (16
lasers, 1024 firings) and the level sizes (levels 0..3: 8 x 256, 4 x 128, 4 x 64, 4 x 32)
make a metre several pixels at the refined levels (level 0: 1.4 degrees a column, 0.25 m
at 10 m). The features are those of a one-layer per-pixel encoder trained with it, so the
test isolates the refiner: no backbone, association or transport.

After training, on fixed offsets of the same pairs, the refined pose must be at most 0.3x
the start's error, in translation and in rotation. The bar can be missed: the same training
with the residual cut (every level returns its start) or with a zero cost volume (no
feature of the target, every point its own match) must miss it.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

import lidarreg
from lidarreg.geometry import compose_qt, rre_deg, rte, se3_from_qt, se3_to_qt
from lidarreg.layers import PWCPoseRefiner, PyramidLevel, RegistrationLoss
from lidarreg.layers.cost_volume import CostVolumeOutput
from lidarreg.data.sim import LidarModel, SimulatedPairs

ELEVATIONS = tuple(float(e) for e in np.round(np.linspace(2.0, -24.0, 16), 4))
LIDAR = LidarModel("refine16", ELEVATIONS, 1024, 80.0)
_HALF = (ELEVATIONS[0] - ELEVATIONS[-1]) / (len(ELEVATIONS) - 1) / 2
SENSOR = lidarreg.Sensor(16, 1024, ELEVATIONS[0] + _HALF, ELEVATIONS[-1] - _HALF, 80.0, rows="elevation",
                         name="refine16")
#: (row, column) strides of levels 0..3 in the range image: 8 x 256, 4 x 128, 4 x 64, 4 x 32
STRIDES = ((2, 4), (4, 8), (4, 16), (4, 32))
CHANNELS = (16, 32, 32, 32)
#: the refiner's MLPs, narrower than the paper's 128 / 64 so that a step takes ~0.1 s
WIDTHS = dict(cost_mlp1=(32, 32, 32), cost_mlp2=(32, 32), upconv_mlp=(32, 32), upconv_mlp2=(32,),
              embedding_mlp=(32, 32), head_mlp=(32, 32))
PAIRS, STEPS, LR = 2, 200, 3e-3
MAX_OFFSET = (1.0, 2.0)  # metres, degrees
RATIO = 0.3


def random_offset(q, t, generator):
    """(q, t) moved by up to MAX_OFFSET: x, y uniform, z a quarter; yaw uniform, roll and pitch a third."""
    B = q.shape[0]
    metres, degrees = MAX_OFFSET
    dt = (torch.rand(B, 3, generator=generator) * 2 - 1) * torch.tensor([metres, metres, metres / 4])
    rv = (torch.rand(B, 3, generator=generator) * 2 - 1) * torch.tensor([degrees / 3, degrees / 3, degrees])
    rv = torch.deg2rad(rv)
    angle = rv.norm(dim=-1, keepdim=True)
    dq = torch.cat([torch.cos(angle / 2), rv / angle.clamp_min(1e-12) * torch.sin(angle / 2)], -1)
    return compose_qt(dq, dt, q, t)


class Encoder(nn.Module):
    """Per-pixel features of every level from its points: LeakyReLU(W [x, y, z, range])."""

    def __init__(self) -> None:
        super().__init__()
        self.fc = nn.ModuleList(nn.Linear(4, c) for c in CHANNELS)

    def forward(self, img) -> list[PyramidLevel]:
        levels = []
        for (sh, sw), fc in zip(STRIDES, self.fc):
            xyz, mask = img.xyz[:, ::sh, ::sw], img.mask[:, ::sh, ::sw]
            x = torch.cat([xyz, xyz.norm(dim=-1, keepdim=True)], -1) / 20.0
            feat = nn.functional.leaky_relu(fc(x), 0.1) * mask[..., None]
            levels.append(PyramidLevel(xyz, feat, mask, img.row_elevation[:, ::sh]))
        return levels


class Setup(nn.Module):
    def __init__(self, sabotage: str | None) -> None:
        super().__init__()
        self.encoder = Encoder()
        self.refiner = PWCPoseRefiner(CHANNELS, windows_target=((9, 31), (7, 21), (5, 15)), residual="procrustes",
                                      **WIDTHS)
        self.loss = RegistrationLoss()
        if sabotage == "cut":  # every level returns its start: the residual is the identity
            for head in self.refiner.head:
                head.register_forward_hook(lambda m, args, out: (torch.zeros_like(out[0]).index_fill(-1, torch.tensor(0), 1.0),
                                                                 torch.zeros_like(out[1]), *out[2:]))
        elif sabotage == "zero_cost":  # nothing of the target: zero costs, every point its own match
            for cv in self.refiner.cost:
                cv.register_forward_hook(lambda m, args, out: CostVolumeOutput(
                    torch.zeros_like(out.cost), args[2] * out.has_match[..., None], out.has_match, out.mass))

    def forward(self, src_img, tgt_img, q, t):
        src, tgt = self.encoder(src_img), self.encoder(tgt_img)
        coarse = src[3]
        return self.refiner(src[:3], tgt[:3], coarse, q, t).poses


@pytest.fixture(scope="module")
def data():
    pairs = SimulatedPairs(LIDAR, frame_gap=5, seed=0, length=PAIRS, pairs_per_world=1, stride=40, dynamic=False)
    src, tgt, T = zip(*[pairs[i] for i in range(PAIRS)])
    proj = lidarreg.RangeProjection(SENSOR)
    return proj(list(src)), proj(list(tgt)), torch.stack(T)


def errors(poses, T):
    X = se3_from_qt(*poses).double()
    T = T.double()
    return rte(X[:, :3, 3], T[:, :3, 3]), rre_deg(X[:, :3, :3], T[:, :3, :3])


def train_and_measure(data, sabotage=None, steps=STEPS):
    """(start RTE, RTE, start RRE, RRE) means over fixed offsets of the training pairs after training."""
    src, tgt, T = data
    q_gt, t_gt = se3_to_qt(T)
    torch.manual_seed(0)
    setup = Setup(sabotage)
    opt = torch.optim.Adam(setup.parameters(), lr=LR)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=LR, total_steps=steps, pct_start=0.2)
    gen = torch.Generator().manual_seed(1)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for _ in range(steps):
            q0, t0 = random_offset(q_gt, t_gt, gen)
            poses = setup(src, tgt, q0, t0)
            loss = setup.loss(poses, q_gt, t_gt).total
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        with torch.no_grad():
            starts = [random_offset(q_gt, t_gt, torch.Generator().manual_seed(100 + k)) for k in range(3)]
            out = [setup(src, tgt, q0, t0)[0] for q0, t0 in starts]
    finally:
        torch.set_num_threads(before)
    s = [errors(p, T) for p in starts]
    e = [errors(p, T) for p in out]
    mean = lambda xs, i: float(torch.cat([x[i] for x in xs]).mean())  # noqa: E731
    return mean(s, 0), mean(e, 0), mean(s, 1), mean(e, 1)


def test_refiner_corrects_its_start(data):
    st, et, sr, er = train_and_measure(data)
    print(f"RTE {st:.3f} -> {et:.3f} m, RRE {sr:.3f} -> {er:.3f} deg")
    assert et <= RATIO * st, (st, et)
    assert er <= RATIO * sr, (sr, er)


@pytest.mark.parametrize("sabotage", ["cut", "zero_cost"])
def test_broken_refiner_misses_the_bar(data, sabotage):
    st, et, sr, er = train_and_measure(data, sabotage)
    print(f"{sabotage}: RTE {st:.3f} -> {et:.3f} m, RRE {sr:.3f} -> {er:.3f} deg")
    assert et > RATIO * st or er > RATIO * sr
