"""Wall time of one full evaluation (``smlib.evaluate.evaluate_model``) of the pretrained model.

    OMP_NUM_THREADS=1 python benchmarks/bench_evaluation.py [--checkpoint pretrained/cpu] [--data DIR]
        [--n-samples N] [--steps 50] [--repeats 3] [--threads 1]

The classifiers are trained (or loaded) once, outside the timed runs, as they are in practice:
one ``classifiers.pt`` per data split. The timed part is everything else: batched DDIM sampling
of the generated windows, classifier features, forward kinematics, nearest neighbours, FID/KID
with bootstrap intervals and the real floors. Without a checkpoint a freshly initialised
cpu-preset denoiser stands in (same architecture, so the same cost; its scores mean nothing).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # run from a checkout without installing
from smlib import evaluate as E  # noqa: E402
from smlib.classifiers import resolve_classifiers  # noqa: E402
from smlib.data import load_dataset  # noqa: E402
from smlib.diffusion import Diffusion  # noqa: E402
from smlib.models import Denoiser, ModelConfig, count_parameters  # noqa: E402
from smlib.recipe import TrainConfig  # noqa: E402
from smlib.runs import Run, load_run  # noqa: E402

STAGES = ("sampling", "features", "scores")


def stand_in_run(data) -> Run:
    """An untrained cpu-preset run on ``data``: the pretrained model's architecture and cost."""
    cfg = TrainConfig.preset("cpu")
    cfg.model = ModelConfig.preset("cpu", n_channels=len(data.normalizer.active))
    torch.manual_seed(0)
    return Run(model=Denoiser(cfg.model).eval(), diffusion=Diffusion(cfg.schedule, cfg.num_timesteps),
               normalizer=data.normalizer, config=cfg, step=0, history={}, data_hash=data.data_hash,
               path=ROOT / "pretrained" / "untrained" / "checkpoint.pt")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=str(ROOT / "pretrained" / "cpu"), help="RUN_DIR or checkpoint.pt")
    parser.add_argument("--data", default=os.environ.get("SMLIB_DATA"), help="data the run was trained on")
    parser.add_argument("--n-samples", type=int, help="generated windows (default: as many as held out)")
    parser.add_argument("--steps", type=int, default=50, help="DDIM steps")
    parser.add_argument("--repeats", type=int, default=3, help="timed evaluations (best is reported)")
    parser.add_argument("--threads", type=int, help="torch.set_num_threads")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    data = load_dataset(args.data, progress=False)
    checkpoint = Path(args.checkpoint)
    if (checkpoint / "checkpoint.pt").is_file() or checkpoint.is_file():
        run = load_run(checkpoint)
        what = f"{checkpoint} (step {run.step})"
    else:
        run, what = stand_in_run(data), "untrained cpu-preset denoiser (no checkpoint found; timing only)"

    start = time.perf_counter()
    classifiers = resolve_classifiers(data, run_dir=Path(run.path).parent, say=lambda m: print(m))
    classifier_s = time.perf_counter() - start

    results = [E.evaluate_model(run, data, classifiers, n_samples=args.n_samples, sampling_steps=args.steps, say=print)
               for _ in range(args.repeats)]
    best = min(results, key=lambda m: m["seconds_total"])

    print(f"model      : {what}, {count_parameters(run.model) / 1e6:.2f}M parameters")
    print(f"data       : {len(data.train)} train / {len(data.heldout)} held-out windows")
    print(f"evaluation : {best['n_generated']} generated windows, DDIM-{args.steps}, batched; "
          f"torch threads {torch.get_num_threads()}, best of {args.repeats}\n")
    print(f"{'stage':<44}{'seconds':>10}")
    print(f"{'classifiers (once per data split, not timed)':<44}{classifier_s:>10.2f}")
    labels = {"sampling": f"DDIM-{args.steps} sampling", "features": "features, kinematics, nearest neighbours",
              "scores": "FID / KID, bootstrap intervals, real floors"}
    for stage in STAGES:
        print(f"{labels[stage]:<44}{best[f'seconds_{stage}']:>10.2f}")
    print(f"{'total (one evaluation)':<44}{best['seconds_total']:>10.2f}")
    print(f"\nFID {best['fid']:.4g} (real floor {best['fid_real_floor']:.4g}), "
          f"{best['n_generated'] / best['seconds_sampling']:.0f} windows/s sampled")


if __name__ == "__main__":
    main()
