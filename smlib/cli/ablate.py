"""``smlib ablate``: the paper's comparison and ablation (``ablation.run_ablation``), printed with its
agreement with the paper's order. In fast mode every budget name gives the quick budget."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from smlib.ablation import BUDGETS, VARIANTS, compare_with_paper, effective_budget, run_ablation
from smlib.config import data_dir
from smlib.data import load_dataset
from smlib.xia import ensure_xia

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``smlib ablate``."""
    parser.add_argument("--preset", choices=tuple(BUDGETS), default="cpu",
                        help="budget: quick (seconds), cpu (~50 min on 2 cores), gpu (reference scale)")
    parser.add_argument("--data", help="BVH folder, mocap_xia.zip or prepared .npz "
                                       "(default: $SMLIB_DATA or the downloaded 56-file subset)")
    parser.add_argument("--out", required=True, type=Path, help="study folder (runs/, classifiers.pt, results/)")
    parser.add_argument("--results", type=Path, help="where the CSVs and the chart go (default OUT/results)")
    parser.add_argument("--variants", nargs="+", choices=tuple(VARIANTS), default=list(VARIANTS), metavar="VARIANT",
                        help=f"which models (default all): {', '.join(VARIANTS)}")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0], metavar="SEED", help="training seeds (default 0)")
    parser.add_argument("--max-steps", type=int, help="training steps per variant (default: the budget's)")
    parser.add_argument("--n-samples", type=int, help="generated windows per evaluation (default: the budget's)")
    parser.add_argument("--device", help="auto, cpu or cuda[:N] (default: the budget's)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    """Run (or finish) the study in ``--out`` and print its table."""
    source = args.data if args.data is not None else data_dir()
    if source is None:
        source = ensure_xia()
    budget = effective_budget(args.preset)
    if budget.name != args.preset:
        print(f"fast mode (SMLIB_FAST=1): using the quick budget instead of {args.preset!r}")
    start = time.perf_counter()
    result = run_ablation(budget, load_dataset(source, progress=not args.quiet), args.out,
                          variants=args.variants, seeds=args.seeds, max_steps=args.max_steps,
                          n_samples=args.n_samples, progress=not args.quiet, results_dir=args.results,
                          device=args.device)
    print(result.table())
    agreement = compare_with_paper(result.summary)
    print(f"\nKendall tau (measured vs paper order): {agreement['kendall_tau']:.2f}; pairs ordered as in the "
          f"paper {len(agreement['agree'])}, the other way {len(agreement['disagree'])}, within the "
          f"intervals {len(agreement['unresolved'])}")
    print(f"wrote {result.csv_path}, {result.summary_path.name} and {result.figure_path.name} "
          f"in {time.perf_counter() - start:.0f} s")
    return 0
