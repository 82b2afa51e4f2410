"""Motion editing with the pretrained model, measured: trajectory following, in-betweening,
long clips by outpainting, and the wall time of a 10-second transfer and generation.

    OMP_NUM_THREADS=1 python benchmarks/bench_editing.py --split validation   # decisions
    OMP_NUM_THREADS=1 python benchmarks/bench_editing.py --skip-timing --out results/editing_pretrained_cpu.json
    python benchmarks/bench_editing.py --timing-only --out results/editing_timing.json  # idle machine

Every real clip of ``--split`` gives a path (its root) and a source (its frames). Trajectory
following walks the path in the clip's style and content: the result's root is the path itself,
so what is measured is how well the pose keeps pace with it: the path the root head would have
taken on its own (``keep_path=False``, from the same start) against the given one, and the
skating before and after ``postprocess.remove_foot_skating``, against the source's. In-betweening keeps the first
and last ``--keep`` frames and fills the rest; the worst frame near the two joins
(``metrics.seam_peaks``) is compared with the source's at the same frames. Long clips
(``--seconds`` s, every style, walking) are chained 64-frame windows; the worst frame near their
seams is compared with the worst frame of spans elsewhere, and each 32-frame window's style
accuracy and jitter with those of 32-frame samples.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout without installing
from smlib.classifiers import resolve_classifiers  # noqa: E402
from smlib.data import load_dataset  # noqa: E402
from smlib.editing import follow_path, generate_long, inbetween, root_of, transfer  # noqa: E402
from smlib.normalize import turn_ground  # noqa: E402
from smlib.evaluate import clip_predictions, jsonable  # noqa: E402
from smlib.features import foot_contacts  # noqa: E402
from smlib.metrics import FPS, foot_skating, jitter, joint_positions, seam_peaks  # noqa: E402
from smlib.postprocess import remove_foot_skating  # noqa: E402
from smlib.recipe import FINAL_TIMESTEP  # noqa: E402
from smlib.runs import load_run  # noqa: E402
from smlib.xia import CONTENTS, STYLES  # noqa: E402
from timing import best_of  # noqa: E402


GUIDANCES = (0.0, 0.1, 0.3, 1.0)  # root guidance scales tried for trajectory following


def skating(features: np.ndarray, cleanup: bool) -> float:
    """Foot skating of one clip ``[T, 132]`` (contacts found from its own joint positions)."""
    positions = remove_foot_skating(features).world_positions() if cleanup else joint_positions(features[None])[0]
    return foot_skating(positions, foot_contacts(positions))


def aligned_ground(features: np.ndarray, path: np.ndarray) -> np.ndarray:
    """The clip's ground path ``[T, 2]`` moved and turned to start where and as ``path`` [T, 3] does."""
    root = root_of(features)
    turn = path[0, 2] - root[0, 3]
    ground = root[:, [0, 2]] - root[:1, [0, 2]]
    return turn_ground(ground[None], np.array([turn]))[0] + path[:1, :2]


def measure_paths(run, data, indices, guidances, seed) -> list[dict]:
    rows = []
    real = [skating(data.clips[i], False) for i in indices]  # the sources' own, the same at every scale
    for g in guidances:
        raw, clean, err = [], [], []
        for i in indices:
            source = data.clips[i]
            path = root_of(source)[:, [0, 2, 3]]
            labels = int(data.clip_styles[i]), int(data.clip_contents[i])
            out = follow_path(run, path, *labels, root_guidance=g, seed=seed)[0]
            free = follow_path(run, path, *labels, root_guidance=g, seed=seed, keep_path=False)[0]
            err.append(float(np.linalg.norm(aligned_ground(free, path) - path[:, :2], axis=-1).mean()))
            raw.append(skating(out, False))
            clean.append(skating(out, True))
        rows.append({"root_guidance": g, "n": len(indices), "root_head_error": float(np.mean(err)),
                     "skating": float(np.mean(raw)), "skating_cleaned": float(np.mean(clean)),
                     "skating_real": float(np.mean(real)),
                     "skating_cleaned_ratio": float(np.mean(clean) / np.mean(real))})
        print(f"trajectory, root guidance {g}: root head's path error {rows[-1]['root_head_error']:.2f}, skating "
              f"{rows[-1]['skating']:.2f} -> {rows[-1]['skating_cleaned']:.2f} after clean-up "
              f"(real {rows[-1]['skating_real']:.2f}, {rows[-1]['skating_cleaned_ratio']:.2f}x)")
    return rows


def synthetic_paths(n_frames: int = 90, speed: float = 15.0) -> dict[str, np.ndarray]:
    """Three drawn paths ``[T, 2]`` (x, z) at a walking speed (units/s): a line, a circle, an S."""
    s = np.arange(n_frames) * speed / FPS  # arc length
    radius = 30.0
    circle = np.stack([radius * np.sin(s / radius), radius * (1 - np.cos(s / radius))], 1)
    wave = np.stack([8.0 * np.sin(2 * np.pi * s / s[-1]), s], 1)
    return {"line": np.stack([np.zeros_like(s), s], 1), "circle": circle, "s-curve": wave}


def measure_drawn_paths(run, guidances, seed) -> list[dict]:
    """Every style walking three drawn paths, at each root guidance scale."""
    rows = []
    walk = CONTENTS.index("walk")
    for g in guidances:
        raw, clean, shake = [], [], []
        for name, path in synthetic_paths().items():
            for style in range(len(STYLES)):
                out = follow_path(run, path, style, walk, root_guidance=g, seed=seed + style)[0]
                raw.append(skating(out, False))
                clean.append(skating(out, True))
                shake.append(jitter(joint_positions(out[None])))
        rows.append({"root_guidance": g, "n": len(raw), "skating": float(np.mean(raw)),
                     "skating_cleaned": float(np.mean(clean)), "jitter": float(np.mean(shake))})
        print(f"drawn paths, root guidance {g}: skating {rows[-1]['skating']:.2f} -> {rows[-1]['skating_cleaned']:.2f} "
              f"after clean-up, jitter {rows[-1]['jitter']:.1f}")
    return rows


def ground_speed(features: np.ndarray) -> np.ndarray:
    """Per-frame ground speed ``[T - 1]`` (units per frame) of a clip ``[T, 132]``."""
    return np.linalg.norm(np.diff(root_of(features)[:, [0, 2]], axis=0), axis=1)


def measure_inbetween(run, data, indices, keep, resamples, seed) -> list[dict]:
    """The kept frames are the source's by construction (``inbetween`` copies them; a test checks
    it); what is measured is the join, by its worst frame (``seam_peaks``), and the filled
    frames' walking speed against the source's over the same frames."""
    rows = []
    for resample in resamples:
        joins, real_joins, speed_error, speed = [], [], [], []
        for i in indices:
            source = data.clips[i]
            T = len(source)
            if T < 2 * keep + 8:
                continue
            out = inbetween(run, source, keep, keep, int(data.clip_styles[i]), int(data.clip_contents[i]),
                            resample=resample, seed=seed)[0]
            seams = [keep, T - keep]
            joins.append(seam_peaks(joint_positions(out[None]), seams)[0])
            real_joins.append(seam_peaks(joint_positions(source[None]), seams)[0])
            gap = slice(keep - 1, T - keep)
            source_speed = ground_speed(source)[gap]
            speed_error.append(float(np.abs(ground_speed(out)[gap] - source_speed).mean()))
            speed.append(float(source_speed.mean()))
        rows.append({"resample": resample, "n": len(joins), "keep": keep,
                     "join_peak": float(np.mean(joins)), "join_peak_real": float(np.mean(real_joins)),
                     "join_peak_ratio": float(np.mean(joins) / np.mean(real_joins)),
                     "gap_speed_error": float(np.mean(speed_error)), "gap_speed_real": float(np.mean(speed))})
        print(f"in-betweening, resample {resample}: worst frame at the joins {rows[-1]['join_peak']:.1f} vs real "
              f"{rows[-1]['join_peak_real']:.1f} ({rows[-1]['join_peak_ratio']:.2f}x); speed between the joins off by "
              f"{rows[-1]['gap_speed_error']:.3f} units/frame (real speed {rows[-1]['gap_speed_real']:.3f})")
    return rows


def measure_long(run, classifiers, seconds, seed) -> dict:
    n_frames = int(seconds * FPS)
    walk = CONTENTS.index("walk")
    long = [generate_long(run, s, walk, n_frames, seed=seed + s) for s in range(len(STYLES))]
    features = np.concatenate([c.features for c in long])  # [8, T, 132]
    at_seams, elsewhere = seam_peaks(joint_positions(features), long[0].seams)
    windows = [features[s, a:a + 32] for s in range(len(STYLES)) for a in range(0, n_frames - 31, 32)]
    labels = np.repeat(np.arange(len(STYLES)), len(windows) // len(STYLES))
    _, predicted = clip_predictions(classifiers, windows)
    short = []
    for s in range(len(STYLES)):
        x = torch.randn((len(windows) // len(STYLES), run.n_diffused, 32), generator=torch.Generator().manual_seed(seed + s))
        result = run.diffusion.ddim_sample(run.model, x_T=x, sampling_steps=50, final_timestep=FINAL_TIMESTEP,
                                           style=torch.full((len(x),), s), content=torch.full((len(x),), walk))
        short.append(run.decode(result))
    short = np.concatenate(short)
    _, predicted_short = clip_predictions(classifiers, list(short))
    out = {"seconds": seconds, "n_frames": n_frames, "seams": long[0].seams, "seam_peak": at_seams,
           "peak_elsewhere": elsewhere, "seam_ratio": at_seams / elsewhere,
           "window_style_accuracy": float((predicted == labels).mean()),
           "window_jitter": jitter(joint_positions(np.stack(windows))),
           "short_style_accuracy": float((predicted_short == labels).mean()),
           "short_jitter": jitter(joint_positions(short))}
    print(f"long clips ({seconds} s): worst frame at the seams {at_seams:.1f} vs {elsewhere:.1f} for spans elsewhere "
          f"({out['seam_ratio']:.2f}x); 32-frame windows: style accuracy {out['window_style_accuracy']:.3f} "
          f"(32-frame samples {out['short_style_accuracy']:.3f}), jitter {out['window_jitter']:.1f} "
          f"(32-frame samples {out['short_jitter']:.1f})")
    return out


def measure_timing(run, seconds, repeats) -> dict:
    n_frames = int(seconds * FPS)
    source = generate_long(run, "neutral", "walk", n_frames).features[0]
    walk = CONTENTS.index("walk")
    table = {
        f"transfer {seconds:g} s into 8 styles, SDEdit t0=0.5, DDIM 50":
            lambda: transfer(run, source, "all", 0.5, content=walk),
        f"transfer {seconds:g} s into 8 styles, inversion t0=0.5, DDIM 50":
            lambda: transfer(run, source, "all", 0.5, method="inversion", content=walk, source_style="neutral"),
        f"generate {seconds:g} s in one window, DDIM 50": lambda: run.diffusion.ddim_sample(
            run.model, x_T=torch.randn(1, run.n_diffused, n_frames), sampling_steps=50, final_timestep=FINAL_TIMESTEP,
            style=torch.zeros(1, dtype=torch.long), content=torch.full((1,), walk)),
        f"generate {seconds:g} s by outpainting (64-frame windows), DDIM 50":
            lambda: generate_long(run, "neutral", "walk", n_frames),
    }
    times = {name: best_of(repeats, fn) for name, fn in table.items()}
    print(f"\n{'operation':64} {'seconds':>8}   (torch threads {torch.get_num_threads()})")
    for name, t in times.items():
        print(f"{name:64} {t:8.2f}")
    return {"threads": torch.get_num_threads(), "repeats": repeats, "seconds": times}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", help="RUN_DIR (default: the pretrained model)")
    parser.add_argument("--classifiers", help="classifiers.pt (default: trained on the run's training clips)")
    parser.add_argument("--split", default="heldout", choices=("validation", "heldout"))
    parser.add_argument("--keep", type=int, default=10, help="in-betweening: frames kept at each end")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--timing-only", action="store_true")
    parser.add_argument("--skip-paths", action="store_true", help="skip trajectory following")
    parser.add_argument("--skip-timing", action="store_true", help="skip the wall-time table")
    parser.add_argument("--out", help="write the measurements here (JSON)")
    args = parser.parse_args()

    run = load_run(args.checkpoint)
    name = "pretrained/cpu" if args.checkpoint is None else Path(args.checkpoint).name  # no machine paths
    result: dict = {"checkpoint": name, "split": args.split}
    if not args.timing_only:
        data = load_dataset(None, validation="validation" in run.data_split, progress=False)
        indices = np.flatnonzero(data.clip_split == args.split)
        classifiers = resolve_classifiers(data, args.classifiers, Path(run.path).parent, say=lambda *a: None)
        start = time.perf_counter()
        if not args.skip_paths:  # noqa
            result["trajectory"] = measure_paths(run, data, indices, GUIDANCES, args.seed)
            result["drawn_paths"] = measure_drawn_paths(run, GUIDANCES, args.seed)
        result["inbetween"] = measure_inbetween(run, data, indices, args.keep, (0, 2), args.seed)
        result["long"] = measure_long(run, classifiers, args.seconds, args.seed)
        result["measure_seconds"] = time.perf_counter() - start
    if not args.skip_timing:
        result["timing"] = measure_timing(run, args.seconds, args.repeats)
    if args.out:
        Path(args.out).write_text(json.dumps(jsonable(result), indent=1) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
