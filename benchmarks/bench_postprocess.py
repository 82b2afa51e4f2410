"""Post-processing cost and effect per clip, and end-to-end ``generate`` time for the 48-clip grid.

    OMP_NUM_THREADS=1 python benchmarks/bench_postprocess.py --data PATH/TO/bvh [--clips 8] [--checkpoint RUN]

For each of the first ``--clips`` BVH files (30 fps features) it times ``smooth_features`` and
``remove_foot_skating`` on the real clip and on a generated-like copy (the clip with smooth
noise on every rotation and on the root), and reports the foot skating (mean horizontal foot
speed while in contact, units/s) before and after. Then it times
``smlib.sampling.generate(run, "all", "all", sampling_steps=50)``: one batched DDIM-50 call for the
8 styles x 6 contents grid, decoding included (target: <= 2 s). With no ``--checkpoint`` (and no
``pretrained/cpu/checkpoint.pt``) the run is an untrained CPU-preset model; the cost depends only
on the architecture, but the table says which was used. Times are the best of ``--repeats``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.ndimage import gaussian_filter1d

try:
    import smlib  # noqa: F401
except ImportError:  # run from a source checkout without installing
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from smlib import runs, sampling  # noqa: E402
from smlib.bvh import read_bvh  # noqa: E402
from smlib.normalize import Normalizer  # noqa: E402
from smlib.windows import make_windows  # noqa: E402
from smlib.diffusion import Diffusion  # noqa: E402
from smlib.features import features_to_motion, motion_to_features  # noqa: E402
from smlib.models import Denoiser, ModelConfig  # noqa: E402
from smlib.postprocess import remove_foot_skating, smooth_features  # noqa: E402
from smlib.metrics import foot_skating
from smlib.recipe import TrainConfig  # noqa: E402
from smlib.runs import Run, load_run  # noqa: E402
from timing import best_of  # noqa: E402




def generated_like(features: np.ndarray, seed: int) -> np.ndarray:
    """The real clip with temporally smooth noise on every rotation channel and on the root position."""
    rng = np.random.default_rng(seed)
    out = features.copy()
    out[:, :124] += gaussian_filter1d(rng.normal(0, 0.04, (len(out), 124)), 1.0, axis=0)
    out[:, 124:127] += gaussian_filter1d(rng.normal(0, 0.3, (len(out), 3)), 1.0, axis=0)
    return out


def skating(clip: np.ndarray | object, contacts: np.ndarray) -> float:
    motion = features_to_motion(clip) if isinstance(clip, np.ndarray) else clip
    return foot_skating(motion.world_positions(), contacts)


def bench_cleanup(paths: list[Path], repeats: int) -> None:
    print(f"{'clip':<22} {'kind':<10} {'frames':>6} {'smooth ms':>10} {'cleanup ms':>11} "
          f"{'skate before':>13} {'after':>7}")
    totals: dict[str, list[tuple[float, float, float]]] = {"real": [], "generated": []}
    for i, path in enumerate(paths):
        real = motion_to_features(read_bvh(path))
        for kind, clip in (("real", real), ("generated", generated_like(real, i))):
            contacts = real[:, 128:]
            smooth = best_of(repeats, lambda: smooth_features(clip, sigma=1.0))
            cleanup = best_of(repeats, lambda: remove_foot_skating(clip))
            before, after = skating(clip, contacts), skating(remove_foot_skating(clip), contacts)
            totals[kind].append((cleanup, before, after))
            print(f"{path.stem:<22} {kind:<10} {len(clip):>6} {1000 * smooth:>10.2f} {1000 * cleanup:>11.1f} "
                  f"{before:>13.2f} {after:>7.2f}")
    for kind, rows in totals.items():
        seconds, before, after = np.mean(rows, axis=0)
        print(f"mean over {len(rows)} {kind} clips: clean-up {1000 * seconds:.1f} ms per clip, "
              f"skating {before:.2f} -> {after:.2f} units/s")


def untrained_run(paths: list[Path]) -> Run:
    """A CPU-preset run with random weights and a normaliser fitted on the given clips (for timing only)."""
    windows = np.concatenate([make_windows(motion_to_features(read_bvh(p))) for p in paths])
    normalizer = Normalizer.fit(windows)
    cfg = TrainConfig(model=ModelConfig.preset("cpu", n_channels=len(normalizer.active)))
    model = Denoiser(cfg.model, Diffusion(cfg.schedule, cfg.num_timesteps)).eval().requires_grad_(False)
    return Run(model=model, diffusion=Diffusion(cfg.schedule, cfg.num_timesteps), normalizer=normalizer,
               config=cfg, step=0, history={}, data_hash="", path=Path("untrained"))


def bench_grid(run: Run, name: str, steps: int, repeats: int) -> None:
    sampling.generate(run, "all", "all", sampling_steps=2)  # warm up
    seconds = best_of(repeats, lambda: sampling.generate(run, "all", "all", sampling_steps=steps))
    target = "meets" if seconds <= 2.0 else "misses"
    print(f"\n{'task':<44} {'model':<36} {'s':>6}")
    print(f"{f'generate 8x6 grid, 48 clips, DDIM-{steps}':<44} {name:<36} {seconds:>6.2f}  ({target} the 2 s target)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=os.environ.get("SMLIB_DATA"), help="folder of .bvh files")
    parser.add_argument("--clips", type=int, default=8, help="how many clips to clean up (default 8)")
    parser.add_argument("--checkpoint", type=Path, default=None, help="run folder (default: pretrained/cpu)")
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    if args.data is None:
        parser.error("give --data or set SMLIB_DATA")
    every = sorted(Path(args.data).glob("*.bvh"))
    stride = max(1, len(every) // max(1, args.clips))
    # One clip per stride, shifted by one each time, so that styles and contents both vary.
    paths = [every[min(i * stride + i % stride, len(every) - 1)] for i in range(min(args.clips, len(every)))]
    if not paths:
        parser.error(f"no .bvh files in {args.data}")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s)\n")
    remove_foot_skating(motion_to_features(read_bvh(paths[0])))  # warm up
    bench_cleanup(paths, args.repeats)
    checkpoint = args.checkpoint or runs.pretrained_checkpoint()
    if checkpoint.exists():
        bench_grid(load_run(checkpoint), f"trained ({checkpoint.parent.name})", args.steps, args.repeats)
    else:
        bench_grid(untrained_run(paths), "untrained cpu preset (no checkpoint)", args.steps, args.repeats)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
