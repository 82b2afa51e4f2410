"""Sampling cost for the 8 styles x 6 contents grid: DDIM-50 vs DDPM-1000, and the sampler's own
overhead per step compared with one call of the CPU-preset denoiser.

    OMP_NUM_THREADS=1 python benchmarks/bench_sampling.py [--ddpm] [--threads 1]

The overhead is timed by running the samplers with a zero-cost model (it returns preallocated
outputs), so what is left is the sampler's tensor arithmetic, noise draws and bookkeeping.
The DDPM-1000 wall time is measured only with ``--ddpm`` (1000 network calls); otherwise it is
estimated as 1000 x (network call + DDPM overhead per step) and marked "est.".
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout without installing
from smlib.diffusion import Diffusion  # noqa: E402
from timing import best_of  # noqa: E402

N_STYLES, N_CONTENTS, CHANNELS, FRAMES = 8, 6, 104, 32


def build_network() -> tuple[nn.Module, str]:
    """The CPU-preset ``smlib.models.Denoiser`` in eval mode, or a stand-in conv net if it is missing."""
    try:
        from smlib.models import Denoiser, ModelConfig

        model = Denoiser(ModelConfig.preset("cpu", n_channels=CHANNELS), Diffusion())
        name = "smlib.models.Denoiser (cpu preset)"
    except ImportError:
        model = nn.Sequential(nn.Conv1d(CHANNELS, 128, 3, padding=1), nn.SiLU(), nn.Conv1d(128, CHANNELS, 3, padding=1))
        name = "stand-in conv net (smlib.models unavailable)"
    parameters = sum(p.numel() for p in model.parameters())
    return model.eval(), f"{name}, {parameters / 1e6:.2f}M parameters"


class ZeroCostModel:
    """Returns the same preallocated prediction and heads every call: the sampler's cost alone."""

    prediction = "eps"

    def __init__(self, like: torch.Tensor):
        self.out = {"eps": torch.zeros_like(like), "root": torch.zeros(len(like), 4, FRAMES),
                    "contacts": torch.zeros(len(like), 4, FRAMES)}

    def __call__(self, x_t, t, **cond):
        return self.out




def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ddim-steps", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=5, help="timing repeats (best is reported)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument("--ddpm", action="store_true", help="really run DDPM-1000 with the network")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    diffusion = Diffusion("linear", 1000)
    network, network_name = build_network()
    batch = N_STYLES * N_CONTENTS
    style = torch.arange(N_STYLES).repeat_interleave(N_CONTENTS)
    content = torch.arange(N_CONTENTS).repeat(N_STYLES)
    cond = dict(style=style, content=content) if "Denoiser" in network_name else {}
    x = torch.randn(batch, CHANNELS, FRAMES, generator=torch.Generator().manual_seed(0))
    t = torch.full((batch,), 500)

    with torch.no_grad():
        network(x, t, **cond) if cond else network(x)
        call = lambda: network(x, t, **cond) if cond else network(x)  # noqa: E731
        calls = [best_of(1, call) for _ in range(max(10, 2 * args.repeats))]
    network_s = statistics.median(calls)
    if not cond:  # the stand-in takes no t or labels: wrap it so the samplers can call it
        stand_in = network
        network = lambda x_t, t_, **c: stand_in(x_t)  # noqa: E731

    zero = ZeroCostModel(x)
    generator = torch.Generator().manual_seed(1)
    ddim_overhead = best_of(args.repeats, lambda: diffusion.ddim_sample(zero, x_T=x, sampling_steps=args.ddim_steps, **cond))
    ddim_eta_overhead = best_of(args.repeats, lambda: diffusion.ddim_sample(
        zero, x_T=x, sampling_steps=args.ddim_steps, eta=1.0, generator=generator, **cond))
    ddpm_overhead = best_of(max(1, args.repeats // 2), lambda: diffusion.ddpm_sample(zero, x_T=x, generator=generator, **cond))
    noise_s = best_of(20, lambda: torch.randn(x.shape, generator=generator))  # DDPM / eta > 0 draw one per step
    ddim_total = best_of(1, lambda: diffusion.ddim_sample(network, x_T=x, sampling_steps=args.ddim_steps, **cond))
    if args.ddpm:
        ddpm_total, ddpm_note = best_of(1, lambda: diffusion.ddpm_sample(network, x_T=x, generator=generator, **cond)), ""
    else:
        ddpm_total, ddpm_note = 1000 * (network_s + ddpm_overhead / 1000), " (est.)"

    print(f"network : {network_name}")
    print(f"batch   : {batch} clips [{batch}, {CHANNELS}, {FRAMES}] float32, torch threads {torch.get_num_threads()}")
    print(f"one network call: {network_s * 1e3:.2f} ms (median of {len(calls)})\n")
    rows = [  # (name, network calls, sampler seconds, Gaussian draws per step)
        (f"DDIM-{args.ddim_steps} eta=0", args.ddim_steps, ddim_overhead, 0, f"{ddim_total:.2f}"),
        (f"DDIM-{args.ddim_steps} eta=1", args.ddim_steps, ddim_eta_overhead, 1, "-"),
        ("DDPM-1000", 1000, ddpm_overhead, 1, f"{ddpm_total:.2f}{ddpm_note}"),
    ]
    print(f"{'sampler':<16}{'net calls':>10}{'overhead/step':>15}{'% of a call':>13}{'w/o randn':>11}{'wall (s)':>16}")
    for name, steps, overhead, draws, total in rows:
        per_step = overhead / steps
        rest = max(per_step - draws * noise_s, 0.0)
        print(f"{name:<16}{steps:>10}{per_step * 1e6:>12.0f} us{100 * per_step / network_s:>12.2f}%"
              f"{100 * rest / network_s:>10.2f}%{total:>16}")
    print(f"\n'w/o randn' leaves out the one torch.randn per step of the stochastic samplers ({noise_s * 1e6:.0f} us "
          f"for {x.numel()} values), the draw itself being the algorithm.")
    print(f"\nDDIM-{args.ddim_steps} makes {1000 // args.ddim_steps}x fewer network calls than DDPM-1000: "
          f"{ddpm_total / ddim_total:.1f}x faster end to end here.")


if __name__ == "__main__":
    main()
