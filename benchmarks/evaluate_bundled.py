"""Evaluate a trained RegFormer++ checkpoint and bundle it with its JSON card.

The bars of the bundled weights (held-out simulator seeds, worlds never seen in training,
10-frame-apart pairs): RR >= 95 %, mean RTE <= 0.3 m, mean RRE <= 1 deg and better than GICP
from the identity on the same pairs. Also reported, without tuning to it: the real KITTI
frames of ../shared/data, pairs 1-5 frames apart, against a converged GICP reference.

Usage::

    python benchmarks/evaluate_bundled.py CHECKPOINT [--seeds 1000 1001 1002 1003 1004]
        [--frames 60] [--bundle | --out-dir DIR] [--steps N] [--hours H] [--machine "..."]
        [--command "..."] [--budget "..."] [--run RUN_DIR] [--output-level N] [--update-card]
        [--compare LABEL=CHECKPOINT ...]

``--bundle`` copies the checkpoint to recipes/weights/regformer_pp_kitti_sim.safetensors and
writes the card next to it (config, training command, steps, hours, machine, commit, results,
the validation learning curve of ``--run``); ``--out-dir`` writes both to another folder.
``--update-card`` scores the bundled weights and rewrites only the ``evaluation`` of their card
(the training record stays). Every table has the network's own BEV search alone beside it, on
the same pairs (``bev_search_alone``, ``network_over_search``). ``--output-level N`` bundles the weights with the network's ``output_level`` set to N, ``auto``
to the level the validation picks for the run's best checkpoint (``best.json`` of ``--run``).
``--compare LABEL=CHECKPOINT`` scores another model on the same pairs, recorded under LABEL
beside the network (e.g. ``untrained_refiner=...``: the same network before its refiner was
trained, to say what the training added).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import recipes  # noqa: E402
from lidarreg.evaluation.baselines import make_baseline  # noqa: E402
from lidarreg.evaluation.metrics import registration_errors, summarize  # noqa: E402
from lidarreg.evaluation.ground_truth import refine_ground_truth  # noqa: E402
from lidarreg.data.sim import Simulator  # noqa: E402

from _common import kitti_scan  # noqa: E402


def validated_level(record: dict) -> int:
    """The output level with the lowest ``threshold_error`` (RTE / 2 m + RRE / 5 deg, the ordering of
    the validation) of a validation record's per-level mean errors."""
    from lidarreg.train.validation import threshold_error

    levels = [lv for lv in range(4) if record.get(f"rte_l{lv}") is not None and record.get(f"rre_l{lv}") is not None]
    if not levels:
        raise ValueError("the validation record has no per-level errors (rte_l0 .. rre_l3)")
    return min(levels, key=lambda lv: threshold_error(record[f"rte_l{lv}"], record[f"rre_l{lv}"]))


def with_output_level(path: Path, level: int) -> Path:
    """A copy of the model file ``path`` whose network outputs level ``level`` (same weights and metadata)."""
    from lidarreg.models.checkpoint import checkpoint_info, save_model

    info = checkpoint_info(path)
    model = recipes.create_model(info.name, **{**info.kwargs, "output_level": int(level)})
    model.load_state_dict(recipes.load_model(path).state_dict())
    extra = {k: v for k, v in info.metadata.items() if k in ("train_step", "train_steps", "schedule_step")}
    return save_model(model, path.with_name(f"{path.stem}_level{level}.safetensors"), extra=extra)


def score(method, pairs) -> tuple[dict, list]:
    """RTE / RRE / RR summary with the median ms per pair of ``method`` on ``pairs``, and
    its (4, 4) estimates in pair order."""
    est, gts, times = [], [], []
    method(*pairs[0][:2])  # warm-up
    for src, tgt, T in pairs:
        t0 = time.perf_counter()
        est.append(np.asarray(method(src, tgt), dtype=np.float64))
        times.append(time.perf_counter() - t0)
        gts.append(T)
    rte, rre = registration_errors(np.stack(est), np.stack(gts))
    out = summarize(rte, rre).to_dict()
    out["ms_per_pair"] = 1e3 * float(np.median(times))
    return out, est


def translation_diagnostic(estimates, pairs) -> dict:
    """Has the translation been learned? Compare with the best constant translation.

    ``constant_rte_mean``: mean RTE of predicting the pairs' mean ground-truth translation
    for every pair (an oracle constant, so a lower bound for any constant predictor);
    ``corr_xyz``: Pearson correlation of the estimated and true translation per axis
    (0: the estimate does not follow the motion; 1: it does; None for a constant axis).
    """
    t_est = np.stack([np.asarray(T)[:3, 3] for T in estimates])
    t_gt = np.stack([T[:3, 3] for _, _, T in pairs])
    const = np.linalg.norm(t_gt - t_gt.mean(0), axis=1).mean()
    corr = [float(np.corrcoef(t_est[:, i], t_gt[:, i])[0, 1]) if t_est[:, i].std() > 0 and t_gt[:, i].std() > 0
            else None for i in range(3)]
    return {"constant_rte_mean": float(const), "corr_xyz": corr}


def simulator_pairs(seeds, frames, gap):
    pairs = []
    for seed in seeds:
        scans = Simulator("hdl64", seed=seed).sequence(frames)
        for i in range(frames - gap):
            (ps, Ps), (pt, Pt) = scans[i], scans[i + gap]
            pairs.append((ps, pt, np.linalg.inv(Pt) @ Ps))
    return pairs


def kitti_pairs():
    """The 30 ordered pairs of the six real KITTI frames 1-5 frames apart (both orders), with a
    converged GICP reference."""
    scans = [kitti_scan(i) for i in range(6)]
    gicp = make_baseline("gicp")
    step = [gicp(scans[i], scans[i + 1]) for i in range(5)]  # consecutive frames: GICP converges
    pairs = []
    for gap in range(1, 6):
        for i in range(6 - gap):
            init = np.eye(4)
            for k in range(i, i + gap):
                init = step[k] @ init
            ref = refine_ground_truth(scans[i], scans[i + gap], init, method="gicp").T
            pairs.append((scans[i], scans[i + gap], ref))
            pairs.append((scans[i + gap], scans[i], np.linalg.inv(ref)))
    return pairs


def attribution(ours: dict, search: dict) -> dict:
    """The network's mean errors over all pairs as a fraction of another method's on the same pairs
    (the search alone: < 1 where the learned layers improve on the search)."""
    out = {}
    for k in ("rte_mean_all", "rre_mean_all"):
        a, b = ours.get(k), search.get(k)
        out[k] = None if a is None or not b else a / b
    return out


def _commit() -> str:
    return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()


def _machine() -> str:
    import os
    import platform

    dev = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return f"{platform.machine()} {os.cpu_count()} CPU cores, {dev}, torch {torch.__version__}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1000, 1001, 1002, 1003, 1004])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--gap", type=int, default=10)
    ap.add_argument("--bundle", action="store_true")
    ap.add_argument("--out-dir", type=Path, default=None, help="write weights and card here instead of recipes/weights")
    ap.add_argument("--hours", type=float, default=None, help="training wall time of the weights (for the card)")
    ap.add_argument("--machine", default="", help="where the weights were trained (for the card)")
    ap.add_argument("--run", type=Path, default=None, help="the run folder: its validation records go into the card")
    ap.add_argument("--steps", type=int, default=None, help="training steps of the checkpoint (for the card)")
    ap.add_argument("--command", default="", help="the training command (for the card)")
    ap.add_argument("--budget", default="", help="the training budget used (for the card)")
    ap.add_argument("--update-card", action="store_true",
                    help="score the bundled weights and rewrite only the evaluation of their card (the training "
                         "record stays)")
    ap.add_argument("--compare", action="append", default=[], metavar="LABEL=CHECKPOINT",
                    help="also score this model on the same pairs, recorded under LABEL (repeatable)")
    ap.add_argument("--output-level", default=None, choices=["0", "1", "2", "3", "auto"],
                    help="bundle with this output level; auto: the level the validation of --run picks for its "
                         "best checkpoint (lowest rte_l / 2 m + rre_l / 5 deg in best.json)")
    args = ap.parse_args()
    compare = {}
    for item in args.compare:
        label, sep, path = item.partition("=")
        if not sep or not label or not Path(path).exists():
            ap.error(f"--compare expects LABEL=CHECKPOINT with an existing file, got {item!r}")
        compare[label] = recipes.load_model(path).eval()
    torch.set_num_threads(2)
    ckpt = args.checkpoint
    if ckpt.suffix == ".pt":  # a training checkpoint: export its model first
        from lidarreg.train.trainer import export_training_checkpoint, load_checkpoint

        args.steps = args.steps if args.steps is not None else int(load_checkpoint(ckpt)["step"])
        ckpt = export_training_checkpoint(ckpt, ckpt.with_suffix(".safetensors"))
    if args.output_level == "auto":
        if args.run is not None and (args.run / "best.json").exists():
            args.output_level = str(validated_level(json.loads((args.run / "best.json").read_text())))
            print(f"output level picked by the validation: {args.output_level}")
        else:  # no validation records: the checkpoint's own level
            print("--output-level auto: no best.json in --run (validation off); the checkpoint's output level is kept")
            args.output_level = None
    if args.output_level is not None:
        ckpt = with_output_level(ckpt, int(args.output_level))
    args.checkpoint = ckpt
    model = recipes.load_model(ckpt).eval()
    net = lambda s, t: model.register(s, t)  # noqa: E731
    gicp = make_baseline("gicp")
    # the pipeline with the learned layers taken out: the network's own search, alone
    search = make_baseline("bev-search", model=model) if model.coarse_search is not None else None

    sim = simulator_pairs(args.seeds, args.frames, args.gap)
    ours, est = score(net, sim)
    results = {"simulator": {"seeds": args.seeds, "frames": args.frames, "gap": args.gap, "pairs": len(sim),
                             "regformer_pp": ours, "gicp_identity": score(gicp, sim)[0],
                             "translation_diagnostic": translation_diagnostic(est, sim)}}
    real = kitti_pairs()
    results["kitti_real_1_to_5_frames"] = {"pairs": len(real), "orders": "both",
                                           "reference": "converged GICP (chained init)",
                                           "regformer_pp": score(net, real)[0]}
    for key, pairs in (("simulator", sim), ("kitti_real_1_to_5_frames", real)):
        if search is not None:
            results[key]["bev_search_alone"] = score(search, pairs)[0]
            results[key]["network_over_search"] = attribution(results[key]["regformer_pp"],
                                                              results[key]["bev_search_alone"])
        for label, other in compare.items():
            results[key][label] = score(lambda s, t, m=other: m.register(s, t), pairs)[0]
            results[key][f"network_over_{label}"] = attribution(results[key]["regformer_pp"], results[key][label])
    r, g = results["simulator"]["regformer_pp"], results["simulator"]["gicp_identity"]
    bars = {
        "rr>=0.95": r["rr"] >= 0.95,
        "rte_mean_all<=0.3": (r["rte_mean_all"] or 1e9) <= 0.3,
        "rre_mean_all<=1": (r["rre_mean_all"] or 1e9) <= 1.0,
        "rre_better_than_gicp": (r["rre_mean_all"] or 1e9) < (g["rre_mean_all"] or 1e9),
    }
    results["bars"] = bars
    from tests.realdata import PROPERTY_PAIRS, trained_properties

    frames = sorted({f for pair in PROPERTY_PAIRS for f in pair})
    properties = trained_properties(net, {f: kitti_scan(f) for f in frames})
    results["properties"] = properties
    print(json.dumps(results, indent=2))
    if args.update_card:
        card_path = ROOT / "recipes" / "weights" / "regformer_pp_kitti_sim.json"
        card = json.loads(card_path.read_text())
        commit = _commit()
        card.update(evaluation=results, properties=properties, evaluated_at={"commit": commit, "machine": _machine()})
        card_path.write_text(json.dumps(card, indent=2) + "\n")
        print(f"updated {card_path}")
    if args.bundle or args.out_dir is not None:
        folder = args.out_dir if args.out_dir is not None else ROOT / "recipes" / "weights"
        dest = folder / "regformer_pp_kitti_sim.safetensors"
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(args.checkpoint, dest)
        commit = _commit()
        from safetensors import safe_open

        with safe_open(str(args.checkpoint), framework="pt") as f:
            meta = f.metadata() or {}
        steps = args.steps if args.steps is not None else int(meta.get("schedule_step", meta.get("train_step", 0)))
        training = {"command": args.command, "steps": steps, "budget": args.budget, "commit": commit,
                    "hours": args.hours, "machine": args.machine or _machine()}
        if args.run is not None:
            from lidarreg.train.validation import read_validation

            training["learning_curve"] = [
                {k: r.get(k) for k in ("step", "schedule_step", "rr", "rr_forward", "rr_reverse", "rte_mean_all",
                                       "rre_mean_all", "rte_l0", "rre_l0", "rte_l1", "rre_l1", "rte_l2", "rre_l2",
                                       "rte_l3", "rre_l3", "inject_rr", "inject_offset_rte_mean_all",
                                       "inject_offset_rre_mean_all")} for r in read_validation(args.run)]
        card = {"model": model.config.description or "regformer_pp_kitti", "config": model.config.to_dict(),
                "training": training, "evaluation": results, "properties": properties,
                "properties_note": "tests/realdata.py trained_properties on the real KITTI frames: the worst over its pairs",
                "size_bytes": dest.stat().st_size}
        dest.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")
        print(f"bundled {dest} ({dest.stat().st_size / 2**20:.1f} MiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
