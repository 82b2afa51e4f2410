"""Training throughput of the ``cpu`` and ``gpu`` presets on this machine, in one run.

For each preset, in a fresh subprocess (so peak memory is per preset): the real trainer
(``smlib.train.train``) runs ``warmup + steps`` steps on the Xia data; clips/s comes from the
history rows after the warm-up. FLOPs of one training step (denoiser forward + backward,
discriminator on fake, discriminator step; matmuls and convolutions) are counted with
``torch.utils.flop_counter.FlopCounterMode`` and set against a large matmul's GFLOP/s measured
in the same run (grouped convolutions' backward corrected: torch's counter charges the weight
gradient of a conv with G groups G times over, which for the denoiser's per-clip input filter,
G = batch x channels, inflated the count eightfold). Peak memory: the subprocess's max RSS (and CUDA peak allocation on a GPU).

    python benchmarks/bench_training.py [--data DIR_OR_NPZ] [--steps 20] [--warmup 5]
    python benchmarks/bench_training.py --presets cpu --steps 60 --rounds 3 \
        --compare random_crops=true --compare mirror=true      # the preset as is and changed, alternating

On a CPU-only machine the ``gpu`` preset (~20M parameters, batch 128) is timed for fewer steps
(``--gpu-steps``, default 2) because one of its steps takes seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from math import prod
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout


def matmul_gflops(n: int = 2048, repeats: int = 5, device: str = "cpu") -> float:
    """Best-of-``repeats`` GFLOP/s of an ``n x n`` float32 matmul."""
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        if device == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        a @ b
        if device == "cuda":
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - start)
    return 2 * n**3 / best / 1e9


def grouped_conv_backward_flop(grad_out_shape, x_shape, w_shape, bias, stride, padding, dilation,
                               transposed, output_padding, groups, output_mask, out_shape, **kw) -> int:
    """Each gradient (input, weight) of a conv costs what its forward does: 2 N T |w| (``w`` is
    already per group; T is the output length, the input's for a transposed conv)."""
    spatial = x_shape[2:] if transposed else grad_out_shape[2:]
    forward = 2 * grad_out_shape[0] * prod(spatial) * prod(w_shape)
    return forward * (int(output_mask[0]) + int(output_mask[1]))


def measure(preset: str, data_path: str | None, steps: int, warmup: int, overrides: list[str] = ()) -> dict:
    """One preset (with ``--set``-style ``overrides``): throughput, FLOPs per step, parameters,
    peak memory (run in a subprocess)."""
    from smlib.data import load_dataset
    from smlib.diffusion import Diffusion
    from smlib.models import Denoiser, Discriminator, count_parameters
    from smlib.recipe import TrainConfig
    from smlib.train import apply_overrides, train

    data = load_dataset(data_path, progress=False)
    cfg = apply_overrides(TrainConfig.preset(preset), list(overrides))
    cfg = dataclasses.replace(cfg, max_steps=warmup + steps, log_every=warmup,
                              checkpoint_every=10**9)
    if steps % warmup:  # rows of `warmup` steps each: the first is the warm-up
        cfg = dataclasses.replace(cfg, log_every=1)
    with tempfile.TemporaryDirectory() as tmp:
        history = train(cfg, data, Path(tmp) / "run", progress=False)
    timed = [i for i, s in enumerate(history["step"]) if s > warmup]
    seconds = sum(cfg.log_every * cfg.batch_size / history["clips_per_s"][i] for i in timed)
    clips_per_s = len(timed) * cfg.log_every * cfg.batch_size / seconds

    with tempfile.TemporaryDirectory() as tmp, FlopCounterMode(
            display=False, custom_mapping={torch.ops.aten.convolution_backward: grouped_conv_backward_flop}) as counter:
        train(dataclasses.replace(cfg, max_steps=1), data, Path(tmp) / "run", progress=False)
    model_cfg = dataclasses.replace(cfg.model, n_channels=len(data.normalizer.active))
    result = {
        "preset": preset + "".join(f" {o}" for o in overrides), "batch": cfg.batch_size, "steps": steps,
        "params": count_parameters(Denoiser(model_cfg, Diffusion(cfg.schedule, cfg.num_timesteps))),
        "disc_params": count_parameters(Discriminator(model_cfg)),
        "clips_per_s": clips_per_s, "ms_per_step": 1000 * cfg.batch_size / clips_per_s,
        "gflop_per_step": counter.get_total_flops() / 1e9,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "threads": torch.get_num_threads(),
        "device": "cuda" if torch.cuda.is_available() else "cpu",
    }
    if torch.cuda.is_available():
        result["peak_cuda_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=os.environ.get("SMLIB_DATA"), help="BVH folder or .npz")
    parser.add_argument("--steps", type=int, default=20, help="timed steps per preset")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--gpu-steps", type=int, default=2, help="timed steps of the gpu preset on CPU")
    parser.add_argument("--presets", default="cpu,gpu")
    parser.add_argument("--compare", action="append", default=[], metavar="KEY=VALUE",
                        help="also time each preset with these config overrides (repeatable), alternating")
    parser.add_argument("--rounds", type=int, default=1, help="times each preset (and its --compare) runs")
    parser.add_argument("--set", action="append", default=[], help=argparse.SUPPRESS)
    parser.add_argument("--out", help="also write the rows (and the machine's matmul peak) to this JSON file")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(measure(args.worker, args.data, args.steps, args.warmup, args.set)))
        return

    device = "cuda" if torch.cuda.is_available() else "cpu"
    load, cores = os.getloadavg()[0], os.cpu_count() or 1
    if load > cores:  # shared machine: OpenMP threads stall when cores are taken
        print(f"warning: load average {load:.1f} on {cores} cores; timings are noisy "
              "(try OMP_NUM_THREADS=1, or rerun on a quiet machine)")
    peak = matmul_gflops(device=device)
    rows = []
    variants = [[]] + ([args.compare] if args.compare else [])
    for _ in range(args.rounds):
        for preset in args.presets.split(","):
            steps = args.gpu_steps if preset == "gpu" and device == "cpu" else args.steps
            warmup = min(args.warmup, steps) if preset == "gpu" and device == "cpu" else args.warmup
            for overrides in variants:
                command = [sys.executable, __file__, "--worker", preset, "--steps", str(steps),
                           "--warmup", str(warmup), *(f"--set={o}" for o in overrides)]
                command += ["--data", args.data] if args.data else []
                done = subprocess.run(command, capture_output=True, text=True)
                if done.returncode:
                    sys.exit(f"{preset} preset failed:\n{done.stderr[-2000:]}")
                rows.append(json.loads(done.stdout.strip().splitlines()[-1]))

    print(f"device {device}, {rows[0]['threads']} torch threads, "
          f"{2048}x{2048} matmul: {peak:.1f} GFLOP/s")
    header = ("preset", "params", "D params", "batch", "timed", "clips/s", "ms/step",
              "GFLOP/step", "GFLOP/s", "% matmul", "peak RSS MB")
    print(" | ".join(f"{h:>11}" for h in header))
    for r in rows:
        achieved = r["gflop_per_step"] / (r["ms_per_step"] / 1000)
        cells = (r["preset"], f"{r['params'] / 1e6:.2f}M", f"{r['disc_params'] / 1e6:.2f}M",
                 r["batch"], r["steps"], f"{r['clips_per_s']:.0f}", f"{r['ms_per_step']:.0f}",
                 f"{r['gflop_per_step']:.1f}", f"{achieved:.1f}", f"{100 * achieved / peak:.0f}%",
                 f"{r.get('peak_cuda_mb', r['peak_rss_mb']):.0f}")
        print(" | ".join(f"{c:>11}" for c in cells))
    if args.out:
        from smlib.files import atomic_write_json

        atomic_write_json(args.out, {"command": " ".join(["python", "benchmarks/bench_training.py", *sys.argv[1:]]),
                                     "matmul_gflops": peak, "threads": rows[0]["threads"], "runs": rows})
    print("target: the cpu preset >= 400 clips/s on 2 cores; the reference-scale network does "
          "~14-26 clips/s there.")


if __name__ == "__main__":
    main()
