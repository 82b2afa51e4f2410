"""The data-augmentation and discriminator levers judged on the VALIDATION clips.

Each RUN_DIR is a full training run of the ``cpu`` preset on the validation protocol
(``smlib train --validation``: 32 of the 40 training clips; the 8 validation clips and the
held-out ones unseen), with some of the levers ``random_crops``, ``mirror`` and ``r1_gamma``
on. For each run: ``evaluate.evaluate_model(split="validation")`` with ``--per-window``
generated windows per unpadded validation window (whole-clip intervals), the discriminator's
mean score on its training windows against the validation windows
(``bench_denoiser.discriminator_scores``), and style transfer of the validation clips into
all 8 styles at one t0 (``evaluate.evaluate_transfer``). One pair of classifiers, trained on
the 32 clips, judges every run.

    OMP_NUM_THREADS=1 python benchmarks/augmentation_probes.py --runs base=runs/base_val \\
        crops_mirror=runs/aug_val --out results/validation_augmentation.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_denoiser import discriminator_scores  # noqa: E402
from smlib.classifiers import resolve_classifiers  # noqa: E402
from smlib.data import load_dataset  # noqa: E402
from smlib.evaluate import evaluate_model, evaluate_transfer, fid, jsonable  # noqa: E402
from smlib.features import mirror_features  # noqa: E402
from smlib.metrics import accuracy  # noqa: E402
from smlib.files import atomic_write_json  # noqa: E402
from smlib.runs import load_run  # noqa: E402

LEVERS = ("random_crops", "mirror", "r1_gamma")
SUMMARY = ("nn_train_ratio", "nn_train_ratio_ci95", "foot_skating_ratio", "foot_skating_ratio_ci95", "jitter_ratio",
           "style_accuracy", "content_accuracy", "fid", "fid_real_floor_matched", "root_speed", "root_speed_real",
           "multimodality", "multimodality_real", "diversity", "diversity_real", "quat_norm_abs_error")


def probe(run_dir: Path, data, classifiers, per_window: int, t0: float) -> dict:
    """The validation scores of one run (see the module docstring)."""
    run = load_run(run_dir)
    reference = data.validation.unpadded()
    start = time.perf_counter()
    metrics = evaluate_model(run, data, classifiers, split="validation", n_samples=per_window * len(reference),
                             say=print)
    disc = discriminator_scores(run_dir, data, split="validation")
    transfer = evaluate_transfer(run, data, classifiers, t0s=(t0,), split="validation")
    rows = {row["method"]: row for row in transfer["rows"]}
    config = json.loads((run_dir / "config.json").read_text())
    history = (run_dir / "history.csv").read_text().splitlines()
    wall = float(history[-1].split(",")[-1])
    return {
        "levers": {k: config.get(k, False if k != "r1_gamma" else 0.0) for k in LEVERS},
        "train_wall_s": wall, "summary": {k: metrics[k] for k in SUMMARY},
        "root_speed_over_real": metrics["root_speed"] / metrics["root_speed_real"],
        "multimodality_over_real": metrics["multimodality"] / metrics["multimodality_real"],
        "d_real_train": disc["d_real"], "d_real_validation": disc["d_validation_real"], "d_gap": disc["d_gap"],
        "d_fake_by_t": disc["d_fake_by_t"],
        "transfer": {m: {k: rows[m][k] for k in ("t0", "n", "style_accuracy", "content_accuracy", "pose_ratio",
                                                   "foot_skating", "foot_skating_source")} for m in rows},
        "transfer_style_accuracy_real": transfer["style_accuracy_real"],
        "seconds": time.perf_counter() - start, "metrics": metrics,
    }


def mirrored_real(data, classifiers) -> dict:
    """How the judges see the mirror images of REAL validation windows: content and style
    accuracy of the real windows and of their mirror images, and the content FID between them."""
    windows = data.validation.unpadded()
    result = {"n": len(windows)}
    for name, raw in (("real", windows.windows), ("mirrored", mirror_features(windows.windows))):
        content, style = classifiers.predict(raw)
        result[f"{name}_content_accuracy"] = accuracy(content, windows.contents)
        result[f"{name}_style_accuracy"] = accuracy(style, windows.styles)
    result["fid_real_vs_mirrored"] = fid(classifiers.features(windows.windows)[0],
                                         classifiers.features(mirror_features(windows.windows))[0])
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="*", default=[], metavar="NAME=RUN_DIR")
    parser.add_argument("--classifiers", default=None, help="classifiers.pt for the validation protocol "
                                                            "(trained and written if absent)")
    parser.add_argument("--per-window", type=int, default=4, help="generated windows per validation window")
    parser.add_argument("--t0", type=float, default=0.5, help="the transfer's noise level")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    data = load_dataset(None, validation=True, progress=False)
    classifiers = resolve_classifiers(data, args.classifiers, say=print)
    previous = json.loads(Path(args.out).read_text()) if Path(args.out).is_file() else {}
    result = {"what": "the cpu preset with and without the augmentation levers, 7500 steps, seed 0, trained on "
                      "the 32 validation-protocol clips and scored on the 8 validation clips "
                      "(benchmarks/augmentation_probes.py)", "runs": previous.get("runs", {})}
    result["mirrored_real_windows"] = mirrored_real(data, classifiers)
    print("mirrored real validation windows:", result["mirrored_real_windows"])
    for item in args.runs:
        name, _, path = item.partition("=")
        result["runs"][name] = probe(Path(path), data, classifiers, args.per_window, args.t0)
        summary = result["runs"][name]
        print(name, {k: summary[k] for k in ("d_gap", "root_speed_over_real", "multimodality_over_real")},
              {k: summary["summary"][k] for k in ("nn_train_ratio", "foot_skating_ratio", "style_accuracy")},
              {m: v["style_accuracy"] for m, v in summary["transfer"].items()})
        atomic_write_json(args.out, jsonable(result))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
