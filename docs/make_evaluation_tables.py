"""Print the tables of docs/evaluation.md from the code as it is: the confidence on the hard
validation set, far pairs, and the example table of ``lidarreg eval``.

Every row is given for the bundled network and for its BEV search alone (``bev-search``, no
learned weight) on the same pairs:

* ``hard``: the calibration and the four held-out sets of drives of
  :mod:`lidarreg.evaluation.hard_set` (seeds 6000-6003, 6100-6103, 6300-6303, 6400-6403,
  7000-7010): RR,
  the AUROC of the confidence against success, and the shares of successes and failures
  accepted at the default threshold, per set, and per kind on the first held-out set;
* ``far``: five held-out drives (seeds 6200, 6500, 6600, 6700 and 6800, 200 frames each), pairs 20-40 m apart in
  both orders (every 7th frame with the frames 20-40 m from it, 15 of them spread over the
  distances), and ``lidarreg eval --protocol min-distance:10`` / ``min-distance:20`` on the same
  drives;
* ``real``: the confidence on the real scans of ``../shared/data`` (test data, only checked):
  the 30 ordered pairs of the six KITTI scans, pairs of scans that do not overlap (KITTI,
  nuScenes, Argoverse 1 and 2, fast_gicp against each other, both orders), and the KITTI pair
  000005 -> 000000 with the source moved 30-80 m away and turned by 0 or 90 degrees;
* ``example``: ``lidarreg eval --protocol frame-gap:10`` on a 60-frame drive (seed 0).

Scans are simulated once into ``--cache`` (default ``.cache``, git-ignored).

Usage::

    python docs/make_evaluation_tables.py [hard] [far] [real] [example] [--cache .cache]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lidarreg.evaluation.baselines import estimate  # noqa: E402
from lidarreg.evaluation.harness import evaluate, get_method, open_kitti  # noqa: E402
from lidarreg.evaluation.hard_set import (CALIBRATION_SEEDS, FOURTH_TEST_SEEDS, SECOND_TEST_SEEDS,  # noqa: E402
                                         TEST_SEEDS, THIRD_TEST_SEEDS, hard_pairs)
from lidarreg.evaluation.metrics import registration_errors, summarize_confidence  # noqa: E402

METHODS = (("bundled network", "pretrained"), ("BEV search alone", "bev-search"))
#: the far drives: 6200 (its far pairs prompted the far search's judge), 6500 (drawn after every choice
#: but the far search's 1 m maps), 6600 (drawn after every choice but the pick's), 6700 and 6800 (drawn
#: after every choice)
FAR_SEEDS = (6200, 6500, 6600, 6700, 6800)


def _pct(x: float) -> str:
    return "n/a" if x != x else f"{100 * x:.1f} %"


def _scored(method, pairs):
    """(success (P,), confidence (P,), accepted (P,)) of a method on hard pairs."""
    ok, conf, acc = [], [], []
    for p in pairs:
        e = estimate(method, p.source, p.target)
        if p.T is None:
            ok.append(False)
        else:
            rte, rre = registration_errors(e.transform, p.T)
            ok.append(bool(rte[0] < 2.0 and rre[0] < 5.0))
        conf.append(e.confidence)
        acc.append(e.accepted)
    return np.array(ok), np.array(conf), np.array(acc)


def hard(cache: Path) -> None:
    print("| set | method | pairs | RR | AUROC | successes accepted | failures accepted |")
    print("|---|---|---|---|---|---|---|")
    kinds: dict[str, dict] = {}
    sets = (("calibration (6000-6003)", CALIBRATION_SEEDS), ("held out (6100-6103)", TEST_SEEDS),
            ("second held out (6300-6303)", SECOND_TEST_SEEDS), ("third held out (6400-6403)", THIRD_TEST_SEEDS),
            ("fourth held out (7000-7010)", FOURTH_TEST_SEEDS))
    methods = [(label, get_method(spec)) for label, spec in METHODS]  # the weights read once
    for set_name, seeds in sets:
        pairs = hard_pairs(seeds, cache_dir=cache / "hard")
        for label, method in methods:
            ok, conf, acc = _scored(method, pairs)
            c = summarize_confidence(conf, acc, ok)
            print(f"| {set_name} | {label} | {len(pairs)} | {_pct(ok.mean())} | {c.auroc:.3f} | "
                  f"{_pct(c.accepted_successes)} ({c.successes}) | {_pct(c.accepted_failures)} ({c.failures}) |")
            if set_name.startswith("held"):
                for kind in dict.fromkeys(p.kind for p in pairs):
                    m = np.array([p.kind == kind for p in pairs])
                    kinds.setdefault(kind, {})[label] = (m.sum(), ok[m].sum(), acc[m & ok].sum(), acc[m & ~ok].sum())
    print("\nheld-out set by kind: successes / pairs, accepted successes, accepted failures")
    print("\n| kind | " + " | ".join(label for label, _ in METHODS) + " |")
    print("|---|" + "---|" * len(METHODS))
    for kind, per in kinds.items():
        cells = [f"{s}/{n}, {a}, {f}" for n, s, a, f in (per[label] for label, _ in METHODS)]
        print(f"| {kind} | " + " | ".join(cells) + " |")


def _drive(cache: Path, seed: int, frames: int) -> Path:
    out = cache / "drives" / f"s{seed}_{frames}"
    if not (out / "poses.txt").exists():
        subprocess.run([sys.executable, "-m", "lidarreg", "simulate", "--sensor", "hdl64", "--frames", str(frames),
                        "--seed", str(seed), "--out", str(out), "--no-progress"], check=True)
    return out


def far(cache: Path) -> None:
    from lidarreg.data.datasets import KITTIOdometry

    print("| pairs | method | RR | mean RTE / RRE (successes) | accepted (successes, failures) |")
    print("|---|---|---|---|---|")
    methods = [(label, get_method(spec)) for label, spec in METHODS]  # the weights read once
    for seed in FAR_SEEDS:
        path = _drive(cache, seed, 200)
        ds = KITTIOdometry(path)
        P = ds.poses
        cand = [(i, j) for i in range(0, len(ds), 7) for j in range(i + 1, len(ds))
                if 20.0 <= np.linalg.norm(P[j, :3, 3] - P[i, :3, 3]) <= 40.0]
        chosen = cand[:: max(1, len(cand) // 15)][:15]
        for label, method in methods:
            rows = []
            for i, j in chosen:
                for s, t in ((i, j), (j, i)):
                    e = estimate(method, ds[s].points, ds[t].points)
                    rte, rre = registration_errors(e.transform, np.linalg.inv(P[t]) @ P[s])
                    rows.append((rte[0], rre[0], e.accepted))
            rte, rre, acc = (np.array(x) for x in zip(*rows))
            ok = (rte < 2.0) & (rre < 5.0)
            print(f"| seed {seed}: 20-40 m apart, both orders ({len(rows)}) | {label} | {_pct(ok.mean())} | "
                  f"{rte[ok].mean():.3f} m / {rre[ok].mean():.3f} deg | {acc[ok].sum()}/{ok.sum()}, "
                  f"{acc[~ok].sum()}/{(~ok).sum()} |")
        data = open_kitti(path)
        for protocol in ("min-distance:10", "min-distance:20"):
            for label, method in methods:
                r = evaluate(data, protocol, method)
                s, c = r.summary, r.confidence
                print(f"| seed {seed}: eval {protocol} ({s.pairs}) | {label} | {_pct(s.rr)} | "
                      f"{s.rte_mean_success:.3f} m / {s.rre_mean_success:.3f} deg | "
                      f"{c.accepted_successes * c.successes:.0f}/{c.successes}, "
                      f"{(c.accepted_failures if c.failures else 0) * c.failures:.0f}/{c.failures} |")


def real(cache: Path) -> None:
    """The confidence on the real scans of ../shared/data (test data: checked, never used to choose)."""
    from lidarreg.evaluation.baselines import make_baseline
    from lidarreg.evaluation.ground_truth import refine_ground_truth
    from tests.realdata import DATA, real_scans

    if not DATA.is_dir():
        print(f"the real scans are not there ({DATA})")
        return
    loaded = real_scans()  # every scan once, Argoverse 2 in its lidar's frame
    kitti = [p for name, p, _, _ in loaded if name.startswith("kitti/")]
    first = {}
    for name, p, _, _ in loaded:
        first.setdefault(name.split("/")[0], p)
    scans = {"KITTI": first["kitti"], "nuScenes": first["nuscenes"], "Argoverse 1": first["argoverse1"],
             "Argoverse 2": first["av2"], "fast_gicp": first["fastgicp"]}
    apart = [("KITTI", n) for n in list(scans)[1:]] + [("Argoverse 2", "fast_gicp"), ("nuScenes", "Argoverse 2"),
                                                        ("Argoverse 1", "fast_gicp")]
    gicp = make_baseline("gicp")
    init = np.eye(4)
    for k in range(5):  # consecutive frames: GICP converges
        init = gicp(kitti[k], kitti[k + 1]) @ init
    ref = np.linalg.inv(refine_ground_truth(kitti[0], kitti[5], init, method="gicp").T)  # 000005 -> 000000
    print("| check | method | result |")
    print("|---|---|---|")
    for label, spec in METHODS:
        method = get_method(spec)
        est = [estimate(method, kitti[i], kitti[j]) for i in range(6) for j in range(6) if i != j]
        print(f"| the 30 ordered KITTI pairs | {label} | {sum(bool(e.accepted) for e in est)}/30 accepted, "
              f"lowest {min(e.confidence for e in est):.2f} |")
        worst = []
        for a, b in apart:
            for s_, t_ in ((a, b), (b, a)):
                e = estimate(method, scans[s_], scans[t_])
                worst.append((e.confidence, e.accepted, f"{s_} -> {t_}"))
        print(f"| {len(worst)} pairs that do not overlap | {label} | {sum(not w[1] for w in worst)}/{len(worst)} rejected, "
              f"highest {max(w[0] for w in worst):.2f} ({max(worst)[2]}) |")
        for dist in (30.0, 40.0, 60.0, 80.0):
            for yaw in (0.0, 90.0):
                c, s_ = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
                M = np.array([[c, -s_, 0, dist], [s_, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
                moved = kitti[5].copy()
                moved[:, :3] = kitti[5][:, :3] @ M[:3, :3].T + M[:3, 3]
                e = estimate(method, moved, kitti[0])
                rte, rre = registration_errors(e.transform, ref @ np.linalg.inv(M))
                right = bool(rte[0] < 2.0 and rre[0] < 5.0)
                print(f"| KITTI 000005 -> 000000, source moved {dist:.0f} m, turned {yaw:.0f} deg | {label} | "
                      f"pose {'right' if right else 'wrong'} ({rte[0]:.2f} m), confidence {e.confidence:.2f}, "
                      f"{'accepted' if e.accepted else 'rejected'} |")


def example(cache: Path) -> None:
    path = _drive(cache, 0, 60)
    data = open_kitti(path)
    for _, spec in METHODS + (("GICP", "gicp"),):
        print(evaluate(data, "frame-gap:10", get_method(spec)).format())
        print()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("tables", nargs="*", help="hard, far, real and / or example (default: all four)")
    ap.add_argument("--cache", type=Path, default=ROOT / ".cache")
    args = ap.parse_args()
    warnings.filterwarnings("ignore", message=".*ring index.*")
    tables = args.tables or ["hard", "far", "real", "example"]
    unknown = sorted(set(tables) - {"hard", "far", "real", "example"})
    if unknown:
        ap.error(f"unknown table(s) {', '.join(unknown)}: expected hard, far, real or example")
    for name in tables:
        print(f"## {name}\n")
        {"hard": hard, "far": far, "real": real, "example": example}[name](args.cache)
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
