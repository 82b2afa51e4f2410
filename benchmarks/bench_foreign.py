"""Style transfer on the foreign-clip set, read as a user's clips are read: the baseline of a model.

    python data_scripts/build_foreign_clips.py          # once: the set, in $SMLIB_CACHE/foreign
    OMP_NUM_THREADS=1 python benchmarks/bench_foreign.py --out results/foreign_transfer_pretrained_cpu.json
    OMP_NUM_THREADS=1 python benchmarks/bench_foreign.py --clips DIR --checkpoint RUN_DIR

The scores are ``evaluate.transfer_scores`` (``smlib evaluate --transfer --clips DIR`` gives the
same for any labelled folder). Every clip listed in ``DIR/labels.csv`` goes through ``smlib.clips.read_clip`` (the held-out Xia
clips themselves too, as the ``xia`` rows) and ``editing.transfer`` into all 8 styles at
t0 = 0.5 with the library's defaults (SDEdit, the source's ground path and facing kept, no
contact keeping, no clean-up). Each result is scored against its source:

- ``style_accuracy``: the run's classifiers (``evaluate.clip_predictions``) name the target style;
- ``contact_f1``: its foot contacts (the data's rule on its joint positions) against the source's;
- ``root_path_error``: mean ground distance of the root paths (0 while the path is kept);
- ``toe_contact_height``: mean |height| of the toe joints over the frames they are in contact
  (the floor is y = 0; the source's is ``source_toe_contact_height``), ``toe_min`` the lowest toe
  height in the clip, ``below_floor``: the share of results whose toes go under -1;
- ``root_height_max`` next to ``source_root_height_max``: hips rising;
- ``jitter_ratio``: ``metrics.jitter`` of the result over the source's;
- ``lag``: the shift (frames, within +-0.5 s) that best lines the result's foot heights up with the
  source's, and ``foot_height_correlation`` at no shift: a clip that keeps its timing has 0 and a
  high correlation. The long clips repeat a 2-4 s clip, so a wider search would find the same
  step one repetition away; half a second is under half the shortest repetition.

``--window N`` sets ``transfer``'s window (a clip longer than it is transferred in overlapping
windows; ``--window 100000`` transfers every clip whole) and ``--no-floor`` returns the network's
heights (``floor=False``): both together measure transfer as it was before windows and the floor.

Rows are means over the clips of each variant (``manifest.json``) and their 8 results; long
clips are also listed one by one. This is a measurement, not a test: it changes nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout without installing
from smlib import config  # noqa: E402
from smlib.classifiers import resolve_classifiers  # noqa: E402
from smlib.clips import read_clip  # noqa: E402
from smlib.data import load_dataset  # noqa: E402
from smlib.editing import LONG_WINDOW, transfer  # noqa: E402
from smlib.errors import SmlibError  # noqa: E402
from smlib.evaluate import clip_predictions, jsonable, transfer_scores  # noqa: E402
from smlib.features import joint_positions  # noqa: E402
from smlib.runs import load_run  # noqa: E402
from smlib.xia import CONTENTS, STYLES, read_labels  # noqa: E402

TOES = (5, 10)  # LeftToeBase, RightToeBase
ROOT_HEIGHT = 125


def source_scores(source: np.ndarray, positions: np.ndarray) -> dict:
    toes = positions[:, list(TOES), 1]
    down = toes[source[:, [129, 131]] > 0.5]
    return {"source_toe_contact_height": float(np.abs(down).mean()) if down.size else float("nan"),
            "source_toe_min": float(toes.min()), "source_root_height_max": float(source[:, ROOT_HEIGHT].max())}


def transfer_clip(run, classifiers, features: np.ndarray, style: str, content: str, seed: int,
                  **settings) -> list[dict]:
    """One record per target style for a source clip ``[T, 132]``."""
    out = transfer(run, features, "all", 0.5, content=content, source_style=style, seed=seed, **settings)
    _, predicted = clip_predictions(classifiers, list(out))
    positions = joint_positions(features[None])[0]
    own = source_scores(features, positions)
    return [{"target": STYLES[target], "style_correct": bool(predicted[target] == target),
             **transfer_scores(result, features), **own} for target, result in enumerate(out)]


SUMMED = ("style_correct", "contact_f1", "root_path_error", "toe_contact_height", "source_toe_contact_height",
          "toe_min", "source_toe_min", "root_height_max", "source_root_height_max", "jitter_ratio", "lag",
          "foot_height_correlation")


def summary(records: list[dict]) -> dict:
    row = {"n_clips": len({r["file"] for r in records}), "n_results": len(records)}
    for key in SUMMED:
        values = np.array([float(r[key]) for r in records])
        row["style_accuracy" if key == "style_correct" else key] = float(np.nanmean(values))
    row["toe_min_lowest"] = float(min(r["toe_min"] for r in records))
    row["below_floor"] = float(np.mean([r["toe_min"] < -1 for r in records]))
    row["abs_lag"] = float(np.mean([abs(r["lag"]) for r in records]))
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=Path, default=None, help="the foreign set (default: $SMLIB_CACHE/foreign)")
    parser.add_argument("--checkpoint", help="RUN_DIR (default: the pretrained model)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--variants", nargs="*", help="only these variants (e.g. cmu long)")
    parser.add_argument("--window", type=int, default=LONG_WINDOW, help="transfer window in frames")
    parser.add_argument("--no-floor", action="store_true", help="do not place the results on the floor")
    parser.add_argument("--out", help="write the measurements here (JSON)")
    args = parser.parse_args()
    settings = dict(window=args.window, floor=not args.no_floor)

    folder = args.clips or config.DEFAULT_CACHE / "foreign"
    if not (folder / "labels.csv").is_file():
        raise SystemExit(f"{folder}: no foreign set; build it with python data_scripts/build_foreign_clips.py")
    labels = read_labels(folder)
    manifest = {m["file"]: m for m in json.loads((folder / "manifest.json").read_text())["clips"]}
    run = load_run(args.checkpoint)
    data = load_dataset(None, validation="validation" in run.data_split, progress=False)
    classifiers = resolve_classifiers(data, None, Path(run.path).parent, say=lambda *a: None)
    shortest = 2 * run.config.model.time_multiple
    records, skipped, reading = [], [], []
    start = time.perf_counter()
    for index in np.flatnonzero(data.clip_split == "heldout"):  # the Xia originals: the reference rows
        if args.variants and "xia" not in args.variants:
            break
        name = data.clip_names[index]
        style, content = STYLES[data.clip_styles[index]], CONTENTS[data.clip_contents[index]]
        for record in transfer_clip(run, classifiers, data.clips[index], style, content, args.seed, **settings):
            records.append({"file": name, "variant": "xia", "style": style, "content": content, **record})
    for file, (style, content) in sorted(labels.items()):
        variant = manifest[file]["variant"]
        if args.variants and variant not in args.variants:
            continue
        try:
            clip = read_clip(folder / file, min_frames=shortest)
        except SmlibError as error:
            skipped.append({"file": file, "error": str(error).replace(str(folder) + "/", "")})
            continue
        reading.append(clip.describe().replace(str(folder) + "/", ""))
        for record in transfer_clip(run, classifiers, clip.features, style, content, args.seed, **settings):
            records.append({"file": file, "variant": variant, "style": style, "content": content, **record})
    seconds = time.perf_counter() - start
    variants = sorted({r["variant"] for r in records}, key=lambda v: (v != "xia", v))
    rows = {v: summary([r for r in records if r["variant"] == v]) for v in variants}
    long_clips = {r["file"]: summary([q for q in records if q["file"] == r["file"]])
                  for r in records if r["variant"] == "long"}
    print(f"{'variant':8s} {'clips':>5s} {'style':>6s} {'F1':>5s} {'toe@c':>6s} {'src':>5s} {'toemin':>7s} "
          f"{'<-1':>5s} {'hips':>6s} {'src':>5s} {'jit':>5s} {'|lag|':>5s} {'corr':>5s}")
    for name, row in [*rows.items(), *long_clips.items()]:
        print(f"{name[:8]:8s} {row['n_clips']:5d} {row['style_accuracy']:6.2f} {row['contact_f1']:5.2f} "
              f"{row['toe_contact_height']:6.2f} {row['source_toe_contact_height']:5.2f} {row['toe_min_lowest']:7.2f} "
              f"{row['below_floor']:5.2f} {row['root_height_max']:6.1f} {row['source_root_height_max']:5.1f} "
              f"{row['jitter_ratio']:5.2f} {row['abs_lag']:5.1f} {row['foot_height_correlation']:5.2f}")
    for item in skipped:
        print(f"skipped {item['file']}: {item['error']}")
    print(f"{len(records)} results in {seconds:.0f} s")
    name = "pretrained/cpu" if args.checkpoint is None else Path(args.checkpoint).name  # no machine paths
    result = {"checkpoint": name, "t0": 0.5, "method": "sdedit", "seed": args.seed, **settings, "seconds": seconds,
              "variants": rows, "long_clips": long_clips, "skipped": skipped, "read": reading, "results": records}
    if args.out:
        Path(args.out).write_text(json.dumps(jsonable(result), indent=1) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
