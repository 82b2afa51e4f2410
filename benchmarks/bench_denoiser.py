"""What the denoiser and the discriminator of a trained run do at each noise level.

- the x0 error: the RMS error of the one-step clean estimate ``x0_hat`` of the real unpadded
  held-out windows noised to level t, next to the input's own noise ``sqrt(1 - alpha_bar_t)``
  (``smlib.evaluate.denoising_error``). ``--label`` names the entry written into ``--out``;
  the other entries of an existing file are kept (the committed file's "x0 + filter skip (0.1.0)"
  entry was measured by 0.1.0's code, whose checkpoint format 0.2.0 and later do not read).
- ``--discriminator``: with a FULL run folder (the training checkpoint, which keeps D), D's mean
  score on the real training windows, on the real held-out windows, and on the one-step
  estimates of the training windows noised to each level, made by the online (not the EMA)
  denoiser as in training and shown to D as in training (clamped to the clip range, decoded
  root, contacts as 0/1, the clips' labels). Unlike training, the denoiser gets every label (no
  label dropout) and one noise per window.

    python benchmarks/bench_denoiser.py --label "EDM + filter skip (0.2.0)" \\
        --out results/denoising_error.json
    python benchmarks/bench_denoiser.py --checkpoint runs/cpu --discriminator \\
        --out results/discriminator_by_noise.json

The packaged model is the EMA weights only (no D): ``--discriminator`` needs the training run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

from smlib.data import load_dataset  # noqa: E402
from smlib.evaluate import denoising_error, jsonable  # noqa: E402
from smlib.files import atomic_write_json  # noqa: E402
from smlib.models import Denoiser, Discriminator  # noqa: E402
from smlib.runs import load_checkpoint, load_run  # noqa: E402
from smlib.train import discriminator_input, hard_contacts  # noqa: E402

ERROR_TIMESTEPS = (0, 5, 10, 25, 50, 100, 150, 200, 300, 400, 500, 700, 850, 999)
D_TIMESTEPS = (0, 25, 100, 250, 500, 750, 999)


@torch.no_grad()
def discriminator_scores(run_dir: Path, data, timesteps=D_TIMESTEPS, seed: int = 0, split: str = "heldout") -> dict:
    """D's mean scores: real training windows, real windows of ``split`` ("heldout" or
    "validation": clips D never saw), estimates at each level, and ``d_gap``, the training
    windows' score minus the unseen ones' (how much D tells the clips it was trained on apart)."""
    run = load_run(run_dir)
    state = load_checkpoint(run_dir)  # the full checkpoint: D and the online weights
    if "disc" not in state:
        raise SystemExit(f"{run_dir}: no discriminator in this checkpoint (the training run folder has it)")
    model_cfg = run.config.model
    disc = Discriminator(model_cfg)
    disc.load_state_dict(state["disc"])
    online = Denoiser(model_cfg, run.diffusion)  # D was trained against the online weights, not the EMA's
    online.load_state_dict(state["model"])
    disc.eval()
    online.eval()
    multitask = model_cfg.multitask

    def judge(split: str, t: int | None) -> float:
        dataset = data.dataset(split)
        x0, root = run.normalizer.diffused_channels(dataset.x, multitask)
        style, content = dataset.styles, dataset.contents
        clip = run.config.clip_x0
        if t is None:  # the real clips, as D saw them
            return float(disc(*discriminator_input(x0, root, dataset.contacts, clip, multitask), style, content).mean())
        t_batch = torch.full((len(x0),), t, dtype=torch.long)
        noise = torch.randn(x0.shape, generator=torch.Generator().manual_seed(seed))
        x_t = run.diffusion.q_sample(x0, t_batch, noise)
        out = online(x_t, t_batch, style, content)
        x0_hat = run.diffusion.convert(out[online.prediction], x_t, t_batch, online.prediction, "x0")
        if multitask:
            root = run.normalizer.root_from_head(out["root"], out.get("root_velocity"), model_cfg.root_frame)
        contacts = hard_contacts(out["contacts"]) if multitask else None
        return float(disc(*discriminator_input(x0_hat, root, contacts, clip, multitask), style, content).mean())

    unseen = "heldout" if split == "heldout" else split
    d_real, d_unseen = judge("train", None), judge(unseen, None)
    return {"windows": f"training windows ({len(data.train)})",
            f"{unseen}_windows": f"{split} windows ({len(data.windows(unseen))})",
            "fake": "the one-step estimate x0_hat of each training window noised to level t, shown to D as in training",
            "d_real": d_real, f"d_{unseen}_real": d_unseen, "d_gap": d_real - d_unseen,
            "d_fake_by_t": {str(t): judge("train", t) for t in timesteps}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", help="RUN_DIR (default: the packaged pretrained model)")
    parser.add_argument("--discriminator", action="store_true", help="score D instead (needs a full run folder)")
    parser.add_argument("--label", default="this model", help="the entry of the x0-error file to write")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--split", choices=("heldout", "validation"), default="heldout",
                        help="--discriminator: the unseen real windows (validation: a run trained with --validation)")
    parser.add_argument("--out", help="write the result here (JSON)")
    args = parser.parse_args()
    data = load_dataset(None, validation=args.split == "validation", progress=False)
    name = "pretrained/cpu" if args.checkpoint is None else Path(args.checkpoint).name
    if args.discriminator:
        if args.checkpoint is None:
            raise SystemExit("--discriminator needs --checkpoint RUN_DIR (the training run, which keeps D)")
        result = {"checkpoint": name, **discriminator_scores(Path(args.checkpoint), data, seed=args.seed,
                                                             split=args.split)}
        print(f"D(real train) {result['d_real']:.3f}  D(real {args.split}) {result[f'd_{args.split}_real']:.3f}  "
              + "  ".join(f"D(x0_hat, t={t}) {v:.3f}" for t, v in result["d_fake_by_t"].items()))
    else:
        reference = data.heldout.unpadded()
        error = denoising_error(load_run(args.checkpoint), reference, ERROR_TIMESTEPS, seed=args.seed)
        entry = {"checkpoint": name, **{k: v.tolist() for k, v in error.items()}}
        print(f"{'t':>5} {'x0 error':>9} {'input noise':>12}")
        for t, e, n in zip(entry["timesteps"], entry["error"], entry["input_noise"]):
            print(f"{t:5d} {e:9.4f} {n:12.4f}{'' if e < n else '   (not below the input noise)'}")
        previous = json.loads(Path(args.out).read_text()) if args.out and Path(args.out).is_file() else {}
        result = {**previous, "reference": f"held-out, unpadded windows ({len(reference)})", "seed": args.seed,
                  args.label: entry}
    if args.out:
        atomic_write_json(args.out, jsonable(result))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
