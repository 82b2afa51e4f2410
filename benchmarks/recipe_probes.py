"""Recipe decisions on the VALIDATION split: train the cpu preset with one change, score it there.

Every decision in ``docs/decisions.md`` that says "validation" was made with this script. The
data is loaded with ``validation=True``: 8 validation clips are carved out of the 40 training
clips (``smlib.xia.validation_split``); the model, the normaliser and the classifiers see the
other 32 only, and the held-out clips are never touched. Each probe is
``TrainConfig.preset("cpu")`` plus ``--set`` overrides, trained by ``smlib.train.train`` and
scored by ``smlib.evaluate.evaluate_model(split="validation")`` with one shared pair of
classifiers, plus the one-step denoising error against the noise level (``denoising_error``).

    OMP_NUM_THREADS=1 python benchmarks/recipe_probes.py --name edm --max-steps 3000 \\
        --set model.preconditioning=edm --set model.skip_kernel=0 --out probes/
    python benchmarks/recipe_probes.py --table probes/

Results go to ``OUT/<name>/probe.json``; ``--table`` prints one row per probe.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

from smlib.classifiers import resolve_classifiers  # noqa: E402
from smlib.data import load_dataset  # noqa: E402
from smlib.evaluate import denoising_error, evaluate_model, jsonable  # noqa: E402
from smlib.files import atomic_write_json  # noqa: E402
from smlib.recipe import TrainConfig  # noqa: E402
from smlib.runs import load_run  # noqa: E402
from smlib.train import apply_overrides, train  # noqa: E402

COLUMNS = ("fid", "fid_real_floor_matched", "style_fid", "content_accuracy", "style_accuracy", "jitter_ratio",
           "foot_skating_ratio", "root_speed", "root_speed_real", "nn_train_ratio", "quat_norm_abs_error")


def probe(name: str, assignments: list[str], max_steps: int, seed: int, out: Path, data_path: str | None,
          samples_per_window: int) -> dict:
    data = load_dataset(data_path, validation=True, progress=False)
    cfg = apply_overrides(dataclasses.replace(TrainConfig.preset("cpu"), max_steps=max_steps, seed=seed,
                                              device="cpu"), assignments)
    run_dir = out / name
    start = time.perf_counter()
    train(cfg, data, run_dir, resume=True, progress=False)
    seconds = time.perf_counter() - start
    run = load_run(run_dir)
    classifiers = resolve_classifiers(data, out / "classifiers.pt", say=print)
    reference = data.validation.unpadded()
    metrics = evaluate_model(run, data, classifiers, split="validation", n_samples=samples_per_window * len(reference),
                             say=print)
    error = denoising_error(run, reference)
    result = {"name": name, "set": assignments, "max_steps": max_steps, "seed": seed, "train_seconds": seconds,
              "metrics": metrics, "denoising_error": {k: v.tolist() for k, v in error.items()}}
    atomic_write_json(run_dir / "probe.json", jsonable(result))
    return result


def table(out: Path) -> str:
    rows = [json.loads(p.read_text()) for p in sorted(out.glob("*/probe.json"))]
    header = ["probe", "steps", *COLUMNS, "err t=0", "err t=100", "noise t=100"]
    lines = [" | ".join(header), " | ".join("---" for _ in header)]
    for row in rows:
        m, e = row["metrics"], row["denoising_error"]
        t = e["timesteps"]
        cells = [row["name"], row["max_steps"], *(m.get(k) for k in COLUMNS), e["error"][t.index(0)],
                 e["error"][t.index(100)], e["input_noise"][t.index(100)]]
        lines.append(" | ".join(f"{c:.3g}" if isinstance(c, float) else str(c) for c in cells))
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--name", help="probe name (its folder under --out)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a TrainConfig override")
    parser.add_argument("--max-steps", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--samples-per-window", type=int, default=4,
                        help="generated windows per validation window (the real side is fixed: 28 windows)")
    parser.add_argument("--data", help="BVH folder (default: $SMLIB_DATA or the downloaded subset)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--table", action="store_true", help="print the table of the probes in --out and exit")
    args = parser.parse_args()
    if args.table:
        print(table(args.out))
        return
    result = probe(args.name, args.set, args.max_steps, args.seed, args.out, args.data, args.samples_per_window)
    print(json.dumps({k: result["metrics"].get(k) for k in COLUMNS}, indent=1))


if __name__ == "__main__":
    main()
