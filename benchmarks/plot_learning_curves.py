"""Plot the validation learning curves of training runs side by side (one line per run).

Usage::

    python benchmarks/plot_learning_curves.py RUN_DIR [RUN_DIR ...] --out docs/img/curve.png
        [--labels A B ...] [--title "..."] [--json]

Each RUN_DIR is a ``lidarreg train`` run folder with validation records in its
``metrics.jsonl`` (``validation.every`` > 0). Prints a table of the records (step, RR per
direction, mean RTE / RRE over all pairs, the true-pose injection RR).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lidarreg.evaluation.plots import plot_learning_curves  # noqa: E402
from lidarreg.train.validation import read_validation  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--labels", nargs="+", default=None)
    ap.add_argument("--title", default=None)
    ap.add_argument("--json", action="store_true", help="print the records as JSON")
    args = ap.parse_args()
    labels = args.labels or [p.name for p in args.runs]
    if len(labels) != len(args.runs):
        raise SystemExit("--labels needs one label per run")
    runs = {label: read_validation(run) for label, run in zip(labels, args.runs)}
    plot_learning_curves(runs, args.out, title=args.title)
    if args.json:
        print(json.dumps(runs, indent=1))
        return 0
    print(f"{'run':<28} {'step':>6} {'RR fwd %':>9} {'RR rev %':>9} {'RTE m':>7} {'RRE deg':>8} {'inject RR %':>12}")
    for label, recs in runs.items():
        for r in recs:
            def pct(k):
                return f"{100 * r[k]:9.1f}" if r.get(k) is not None else f"{'-':>9}"
            print(f"{label:<28} {r['step']:>6} {pct('rr_forward')} {pct('rr_reverse')} {r['rte_mean_all']:7.2f} "
                  f"{r['rre_mean_all']:8.2f} {pct('inject_rr'):>12}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
