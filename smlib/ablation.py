"""The paper's comparison (Table 2) and ablation (Table 3) as one reproducible study.

Every variant is trained on the same data, for the same number of steps, from the same seeds,
and judged by ONE pair of classifiers trained once on the training windows, so the numbers
differ only because the models do:

- ``full``: the multi-task model with every loss of Eq. 12;
- ``no_foot`` / ``no_root`` / ``no_physical`` / ``no_disc``: one term (or the discriminator) off;
- ``ddpm``: plain DDPM (Ho et al. 2020), the same U-Net without heads, noise loss only;
- ``findlay``: Findlay et al. (2022), a simpler network without heads, noise + adversarial loss.

Absolute FIDs depend on the feature classifier and the sample count, so they cannot be compared
with the paper's; what can is the ORDER of the variants and their FID RATIO to the full model.
Each run's FID comes with a bootstrap 95% interval and each ratio with a paired bootstrap
interval (the same resampled real set for numerator and denominator).

Layout under ``out_dir``::

    classifiers.pt                      shared by every variant
    runs/<variant>-s<seed>/             checkpoint.pt, history.csv, metrics.json, features.npz
    results/ablation_<preset>.csv       one row per (variant, seed)
    results/ablation_<preset>_summary.csv   one row per variant, over seeds
    results/ablation_<preset>.png       FIDs with intervals, and ratios next to the paper's

``smlib ablate --preset cpu --out ablation/`` runs it; finished runs are skipped and
interrupted ones resume, so the command can simply be started again.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.figure import Figure
from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

from smlib.classifiers import Classifiers, load_classifiers, train_classifiers
from smlib.config import fast_mode
from smlib.data import PreparedData, load_dataset
from smlib.errors import CheckpointError, SmlibError
from smlib.evaluate import evaluate_model
from smlib.files import atomic_write, atomic_write_json
from smlib.layout import n_diffused
from smlib.metrics import fid, resample_rows
from smlib.recipe import TrainConfig, apply_variant, config_differences
from smlib.runs import CHECKPOINT_NAME, load_checkpoint, load_run, read_history
from smlib.train import train

__all__ = [
    "Variant", "VARIANTS", "REFERENCE", "Budget", "BUDGETS", "budget_by_name", "effective_budget", "variant_config",
    "ratio_interval", "shared_classifiers", "MOTION_METRICS", "RUN_COLUMNS", "SUMMARY_COLUMNS", "AblationResult",
    "summarise", "write_csv", "read_csv", "run_ablation", "format_table", "compare_with_paper", "plot_ablation",
]

# ----------------------------------------------------------------------------- the variants


@dataclass(frozen=True)
class Variant:
    """One row of the paper's Tables 2-3. How to train it is ``recipe.apply_variant(cfg, name)``
    (the loss switches of ``losses.ABLATIONS``, the networks of ``recipe.BASELINE_NETWORKS``)."""

    name: str  # a key of losses.ABLATIONS
    label: str  # as printed in the paper
    table: int  # 2 = comparison with earlier methods, 3 = ablation of the multi-task design
    paper_fid: float


VARIANTS: dict[str, Variant] = {v.name: v for v in (
    Variant("full", "Ours (full)", 2, 56.73),
    Variant("no_foot", "w/o foot loss", 3, 74.68),
    Variant("no_root", "w/o root loss", 3, 118.20),
    Variant("no_physical", "w/o physical loss", 3, 139.44),
    Variant("no_disc", "w/o discriminator", 3, 106.29),
    Variant("ddpm", "DDPM (Ho et al., 2020)", 2, 198.67),
    Variant("findlay", "Findlay et al. (2022)", 2, 158.47),
)}
REFERENCE = "full"  # ratios are taken to this variant


# ----------------------------------------------------------------------------- budgets


@dataclass(frozen=True)
class Budget:
    """How much compute the study gets: the same for every variant.

    ``train_preset`` picks the network and optimiser (``TrainConfig.preset``); ``batch_size``
    None keeps the preset's. Evaluation draws ``n_samples`` windows with ``sampler``
    (``sampling_steps`` DDIM steps; DDPM always runs the full chain).
    """

    name: str
    train_preset: str
    max_steps: int | None  # None: the preset's own
    n_samples: int
    sampler: str = "ddim"
    sampling_steps: int = 50
    classifier_steps: int | None = None  # None: smlib.classifiers' default
    n_boot: int = 200
    batch_size: int | None = None
    device: str = "auto"


BUDGETS: dict[str, Budget] = {
    # CI and SMLIB_FAST=1: seconds per variant; the numbers only show that the machinery works.
    "quick": Budget("quick", "cpu", max_steps=4, n_samples=16, sampling_steps=4, classifier_steps=20,
                    n_boot=20, batch_size=16, device="cpu"),
    # The 7-variant study: 3000 steps per variant, 3-6 minutes each on one core (docs/results.md
    # has the measured times). 108 samples = 2 x the 54 unpadded held-out windows, fewer than the
    # 116 unpadded training windows, so the real floor is measured at the same count.
    "cpu": Budget("cpu", "cpu", max_steps=3000, n_samples=108, sampling_steps=50, n_boot=200, device="cpu"),
    # Reference scale: Table 1's network and batch, the preset's 200k steps, 768 full-chain
    # DDPM samples per model as in the reference evaluation.
    "gpu": Budget("gpu", "gpu", max_steps=None, n_samples=768, sampler="ddpm", n_boot=200),
}


def _named(table: dict[str, Any], value: Any, entry_type: type, kind: str) -> Any:
    """``table[value]``, or ``value`` itself if it is an ``entry_type``; SmlibError otherwise."""
    if isinstance(value, entry_type):
        return value
    if value not in table:
        raise SmlibError(f"unknown ablation {kind} {value!r}; valid {kind}s: {', '.join(table)}")
    return table[value]


def budget_by_name(preset: str | Budget) -> Budget:
    """The ``Budget`` called ``preset`` (a ``Budget`` is returned as it is)."""
    return _named(BUDGETS, preset, Budget, "preset")


def effective_budget(preset: str | Budget) -> Budget:
    """``budget_by_name(preset)``, except that in fast mode (``SMLIB_FAST=1``) every preset NAME
    gives ``quick``; a ``Budget`` object is used as it is. ``run_ablation`` takes its budget as
    given: a caller that follows fast mode (``smlib ablate``) resolves the name with this first."""
    budget = budget_by_name(preset)
    return BUDGETS["quick"] if fast_mode() and not isinstance(preset, Budget) else budget


def variant_config(variant: str | Variant, budget: str | Budget = "cpu", seed: int = 0,
                   max_steps: int | None = None, n_channels: int | None = None) -> TrainConfig:
    """The ``TrainConfig`` of ``variant`` under ``budget``: the preset, then the variant's switches.

    ``n_channels`` (the diffused channel count, from the data) is what ``train`` would set; pass
    it to compare the result with a saved run's config.
    """
    variant = _variant(variant)
    budget = budget_by_name(budget)
    cfg = apply_variant(TrainConfig.preset(budget.train_preset), variant.name)
    steps = max_steps or budget.max_steps or cfg.max_steps
    changes: dict[str, Any] = dict(seed=seed, max_steps=steps, device=budget.device,
                                   checkpoint_every=min(cfg.checkpoint_every, steps),
                                   log_every=max(1, min(cfg.log_every, steps // 4)))
    if budget.batch_size is not None:
        changes["batch_size"] = budget.batch_size
    if n_channels is not None:
        changes["model"] = dataclasses.replace(cfg.model, n_channels=n_channels)
    return dataclasses.replace(cfg, **changes)


def _variant(name: str | Variant) -> Variant:
    return _named(VARIANTS, name, Variant, "variant")


# ----------------------------------------------------------------------------- ratio intervals


def ratio_interval(generated: np.ndarray, reference: np.ndarray, real: np.ndarray, n_boot: int = 200,
                   level: float = 0.95, seed: int = 0, groups: np.ndarray | None = None,
                   real_groups: np.ndarray | None = None) -> tuple[float, float, float]:
    """``FID(generated, real) / FID(reference, real)`` and its paired bootstrap ``level`` interval.

    Features ``[N, D]``; ``generated`` and ``reference`` have one row per label pair, in the same
    order (every variant is evaluated on the same labels and seed), so each replicate resamples
    PAIRS of rows, and one resample of the real set serves numerator and denominator: what the
    two models share cancels in the ratio as it does in the point value. Given ``groups`` (the
    real clip each generated row copies its labels from) and ``real_groups`` (each real row's
    clip), a replicate draws whole clips instead of rows (``metrics.bootstrap_ci``).

    Resampling duplicates points, which inflates both FIDs; the replicates are therefore
    re-centred on the point value, in log space (a ratio's spread is multiplicative, and a
    near-zero denominator gives a long upper tail that would drag a mean). Returns
    ``(ratio, low, high)``; NaNs when the reference's FID is 0.
    """
    if len(generated) != len(reference):
        raise SmlibError(f"paired sets must have one row per label pair: {len(generated)} vs {len(reference)} rows")
    if (groups is None) != (real_groups is None):
        raise SmlibError("give both groups (generated rows' clips) and real_groups (real rows' clips), or neither")
    numerator, denominator = fid(generated, real), fid(reference, real)
    if not (numerator > 0 and denominator > 0):
        point = numerator / denominator if denominator > 0 else float("nan")
        return float(point), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    shared = None if groups is None else np.union1d(groups, real_groups)
    logs = []
    while len(logs) < n_boot:
        drawn = None if shared is None else shared[rng.integers(0, len(shared), len(shared))]
        pairs = resample_rows(rng, len(generated), groups, drawn)
        r = real[resample_rows(rng, len(real), real_groups, drawn)]
        if len(pairs) < 2 or len(r) < 2:
            continue
        with np.errstate(divide="ignore"):
            logs.append(np.log(fid(generated[pairs], r)) - np.log(fid(reference[pairs], r)))
    logs = np.array(logs)
    logs = logs[np.isfinite(logs)]
    if not len(logs):
        return float(numerator / denominator), float("nan"), float("nan")
    point = math.log(numerator / denominator)
    logs -= np.median(logs) - point
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.exp(np.percentile(logs, [tail, 100.0 - tail]))
    return float(numerator / denominator), float(low), float(high)


# ----------------------------------------------------------------------------- one run


def _file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def shared_classifiers(data: PreparedData, path: Path, steps: int | None = None,
                       say: Callable[[str], None] = print) -> tuple[Classifiers, str]:
    """The classifiers every variant is judged by, trained once on the train windows and kept in
    ``path``; returns them and the file's sha256 (a cached evaluation is valid only for it).

    Two studies started at once on one folder may both train them: each writes its own file and
    renames it over ``path``, and both then judge by what ``path`` holds."""
    if not path.is_file():
        say(f"training the shared classifiers -> {path.name}")
        train_classifiers(data, steps=steps, seed=0).save(path)  # atomic: a concurrent study reads either file
    return load_classifiers(path, data), _file_sha256(path)


def _ensure_trained(cfg: TrainConfig, data: PreparedData, run_dir: Path, progress: bool,
                    say: Callable[[str], None]) -> None:
    """Train ``run_dir`` to ``cfg.max_steps``: skip it when done, resume it when interrupted."""
    ckpt_path = run_dir / CHECKPOINT_NAME
    if ckpt_path.is_file():
        state = load_checkpoint(ckpt_path)
        different = [d.split(":")[0] for d in config_differences(state["config"], cfg.to_dict())]
        if different or state["data_hash"] != data.data_hash:
            what = ", ".join(different) if different else "the data"
            raise CheckpointError(f"{ckpt_path} was trained with another {what} than this study "
                                  f"asks for; delete {run_dir} or choose another --out")
        if state["step"] >= cfg.max_steps:
            say(f"{run_dir.name}: trained ({state['step']} steps), skipping")
            return
        say(f"{run_dir.name}: resuming at step {state['step']} of {cfg.max_steps}")
    else:
        say(f"{run_dir.name}: training {cfg.max_steps} steps")
    train(cfg, data, run_dir, resume=True, progress=progress)


def _evaluation_key(budget: Budget, n_samples: int, seed: int, step: int, classifiers_sha: str) -> dict[str, Any]:
    return {"n_samples": n_samples, "sampler": budget.sampler, "sampling_steps": budget.sampling_steps,
            "n_boot": budget.n_boot, "seed": seed, "checkpoint_step": step, "classifiers_sha256": classifiers_sha}


def _ensure_evaluated(run_dir: Path, data: PreparedData, classifiers: Classifiers, classifiers_sha: str,
                      budget: Budget, n_samples: int, seed: int, device: str,
                      say: Callable[[str], None]) -> dict[str, Any]:
    """``metrics.json`` of the run, recomputed unless it was made with the same protocol."""
    metrics_path, features_path = run_dir / "metrics.json", run_dir / "features.npz"
    run = load_run(run_dir, device=device)
    key = _evaluation_key(budget, n_samples, seed, run.step, classifiers_sha)
    if metrics_path.is_file() and features_path.is_file():
        cached = json.loads(metrics_path.read_text())
        if cached.get("ablation_key") == key:
            return cached
    say(f"{run_dir.name}: evaluating {n_samples} samples ({budget.sampler})")
    metrics = evaluate_model(run, data, classifiers, n_samples=n_samples, sampler=budget.sampler,
                             sampling_steps=budget.sampling_steps, seed=seed, n_boot=budget.n_boot,
                             features_path=features_path, say=say)
    metrics["ablation_key"] = key
    history = read_history(run_dir)
    metrics["train_seconds"] = float(history["wall_s"][-1]) if len(history.get("wall_s", ())) else None
    atomic_write_json(metrics_path, metrics)
    return metrics


# ----------------------------------------------------------------------------- the study

#: ``evaluate_model`` measures copied into every row as they are (and averaged over seeds).
MOTION_METRICS = ("content_accuracy", "style_accuracy", "foot_skating_ratio", "jitter_ratio",
                  "root_speed", "root_speed_real")
#: Columns of ``results/ablation_<preset>.csv``, one row per (variant, seed).
RUN_COLUMNS = ("variant", "label", "table", "seed", "steps", "train_seconds", "fid", "fid_ci_low",
               "fid_ci_high", "fid_real_floor", "fid_real_floor_matched", "kid", "kid_ci_low",
               "kid_ci_high", "style_fid", "style_fid_ci_low", "style_fid_ci_high",
               "style_fid_real_floor", *MOTION_METRICS, "ratio_to_full", "ratio_ci_low", "ratio_ci_high",
               "paper_fid", "paper_ratio", "n_samples", "sampler", "sampling_steps", "eval_seconds")
#: Columns of ``results/ablation_<preset>_summary.csv``, one row per variant (mean over seeds;
#: ``*_low``/``*_high`` span the widest per-seed 95% interval, ``fid_std`` is the spread over seeds).
SUMMARY_COLUMNS = ("variant", "label", "table", "n_seeds", "steps", "train_seconds", "fid", "fid_std",
                   "fid_low", "fid_high", "fid_real_floor", "fid_real_floor_matched", "kid", "style_fid",
                   *MOTION_METRICS, "ratio_to_full", "ratio_low", "ratio_high", "paper_fid", "paper_ratio")


@dataclass
class AblationResult:
    """What ``run_ablation`` returns: the rows of both tables and where they were written."""

    preset: str
    rows: list[dict[str, Any]]
    summary: list[dict[str, Any]]
    csv_path: Path
    summary_path: Path
    figure_path: Path

    def table(self) -> str:
        return format_table(self.summary)


def _number(value: Any) -> float:
    """A metric as a float; ``metrics.json`` stores NaN (e.g. a ratio to a zero) as null."""
    return float("nan") if value is None else float(value)


def _run_row(variant: Variant, seed: int, metrics: dict[str, Any], budget: Budget) -> dict[str, Any]:
    row: dict[str, Any] = {"variant": variant.name, "label": variant.label, "table": variant.table,
                           "seed": seed, "steps": metrics["checkpoint_step"],
                           "train_seconds": _number(metrics.get("train_seconds"))}
    for key in ("fid", "kid", "style_fid"):
        row[key] = _number(metrics[key])
        row[f"{key}_ci_low"], row[f"{key}_ci_high"] = map(_number, metrics[f"{key}_ci95"])
    row |= {key: _number(metrics.get(key)) for key in ("fid_real_floor", "fid_real_floor_matched",
                                                        "style_fid_real_floor", *MOTION_METRICS)}
    row |= {"paper_fid": variant.paper_fid, "paper_ratio": variant.paper_fid / VARIANTS[REFERENCE].paper_fid,
            "n_samples": metrics["n_generated"], "sampler": budget.sampler, "sampling_steps": metrics["sampling_steps"],
            "eval_seconds": metrics["seconds_total"]}
    return row


def _add_ratios(rows: list[dict[str, Any]], features: dict[tuple[str, int], Path], n_boot: int) -> None:
    """Each run's FID ratio to the full model of the same seed, with a paired bootstrap interval."""
    for row in rows:
        ref = features.get((REFERENCE, row["seed"]))
        if ref is None:
            row["ratio_to_full"] = row["ratio_ci_low"] = row["ratio_ci_high"] = float("nan")
            continue
        with np.load(features[(row["variant"], row["seed"])]) as mine, np.load(ref) as full:
            clips = ({"groups": full["generated_clips"], "real_groups": full["real_clips"]}
                     if "real_clips" in full.files else {})
            ratio = ratio_interval(mine["generated"], full["generated"], full["real"], n_boot, seed=row["seed"], **clips)
        row["ratio_to_full"], row["ratio_ci_low"], row["ratio_ci_high"] = ratio


class _Columns:
    """``col("fid")``: one column of some result rows as floats; ``col.mean("fid")``."""

    def __init__(self, rows: list[dict[str, Any]]):
        self.rows = rows

    def __call__(self, key: str) -> np.ndarray:
        return np.array([_number(r.get(key)) for r in self.rows])  # absent (older rows): NaN

    def mean(self, key: str) -> float:
        return float(np.mean(self(key)))


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per variant over its seeds (in ``VARIANTS`` order): means, the spread over seeds,
    and the widest per-seed interval."""
    summary = []
    for name in [v for v in VARIANTS if any(r["variant"] == v for r in rows)]:
        mine = [r for r in rows if r["variant"] == name]
        col = _Columns(mine)
        mean = col.mean
        first = mine[0]
        summary.append({
            "variant": name, "label": first["label"], "table": first["table"], "n_seeds": len(mine),
            "steps": int(max(col("steps"))), "train_seconds": mean("train_seconds"),
            "fid": mean("fid"), "fid_std": float(np.std(col("fid"), ddof=1)) if len(mine) > 1 else float("nan"),
            "fid_low": float(col("fid_ci_low").min()), "fid_high": float(col("fid_ci_high").max()),
            **{k: mean(k) for k in ("fid_real_floor", "fid_real_floor_matched", "kid", "style_fid",
                                    *MOTION_METRICS, "ratio_to_full")},
            "ratio_low": float(col("ratio_ci_low").min()), "ratio_high": float(col("ratio_ci_high").max()),
            "paper_fid": first["paper_fid"], "paper_ratio": first["paper_ratio"],
        })
    return summary


def _format_value(value: Any) -> Any:
    if isinstance(value, float):
        return "nan" if not math.isfinite(value) else f"{value:.6g}"
    return value


def write_csv(path: Path, rows: list[dict[str, Any]], columns: Sequence[str]) -> Path:
    """Write ``rows`` (dicts) with ``columns`` as the header, atomically; floats to 6 significant digits."""
    import io

    text = io.StringIO()
    writer = csv.DictWriter(text, columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows({k: _format_value(v) for k, v in row.items()} for row in rows)
    return atomic_write(path, lambda handle: handle.write(text.getvalue().encode()), fsync=False)


def read_csv(path: str | os.PathLike) -> list[dict[str, Any]]:
    """A results CSV back as dicts, numbers as floats (ints where whole) and text as text."""
    def parse(value: str) -> Any:
        try:
            number = float(value)
        except ValueError:
            return value
        return int(number) if number.is_integer() and "." not in value and "e" not in value else number

    with open(path, newline="") as f:
        return [{k: parse(v) for k, v in row.items()} for row in csv.DictReader(f)]


def run_ablation(preset: str | Budget, data: PreparedData | str | os.PathLike, out_dir: str | os.PathLike,
                 variants: Sequence[str] = tuple(VARIANTS), seeds: Sequence[int] = (0,),
                 max_steps: int | None = None, n_samples: int | None = None, progress: bool = True,
                 results_dir: str | os.PathLike | None = None, device: str | None = None,
                 say: Callable[[str], None] = print) -> AblationResult:
    """Train and evaluate every ``variant`` x ``seed`` the same way; write the tables and chart.

    ``preset``: ``quick`` | ``cpu`` | ``gpu`` (``BUDGETS``) or a ``Budget`` (fast mode's is
    ``effective_budget(preset)``).
    ``max_steps`` / ``n_samples`` override the budget's for every variant alike. Runs live in
    ``out_dir/runs/<variant>-s<seed>/``; finished ones are skipped and interrupted ones resume.
    The results go to ``results_dir`` (default ``out_dir/results``).
    """
    budget = budget_by_name(preset)
    names = [_variant(v).name for v in ([variants] if isinstance(variants, str) else variants)]
    if not names or not seeds:
        raise SmlibError("run_ablation needs at least one variant and one seed")
    if len(set(names)) != len(names) or len(set(seeds)) != len(seeds):
        raise SmlibError(f"variants and seeds must not repeat; got {names} and {list(seeds)}")
    if max_steps is not None and max_steps < 1:
        raise SmlibError(f"max_steps={max_steps}; expected a positive number of training steps")
    n_samples = budget.n_samples if n_samples is None else int(n_samples)
    if n_samples < 2:
        raise SmlibError(f"n_samples={n_samples}; FID needs at least 2 generated windows")
    if not isinstance(data, PreparedData):
        data = load_dataset(data, progress=progress)
    device = device or budget.device
    eval_device = "cuda" if device == "auto" and torch.cuda.is_available() else ("cpu" if device == "auto" else device)
    if device != budget.device:
        budget = dataclasses.replace(budget, device=device)
    out_dir = Path(out_dir)
    results = Path(results_dir) if results_dir is not None else out_dir / "results"
    out_dir.mkdir(parents=True, exist_ok=True)

    classifiers, classifiers_sha = shared_classifiers(data, out_dir / "classifiers.pt", budget.classifier_steps, say)
    rows, features = [], {}
    for name in names:
        variant = VARIANTS[name]
        for seed in seeds:
            run_dir = out_dir / "runs" / f"{name}-s{seed}"
            cfg = variant_config(variant, budget, seed, max_steps)
            cfg = dataclasses.replace(cfg, model=dataclasses.replace(
                cfg.model, n_channels=n_diffused(len(data.normalizer.active), cfg.model.multitask)))
            _ensure_trained(cfg, data, run_dir, progress, say)
            metrics = _ensure_evaluated(run_dir, data, classifiers, classifiers_sha, budget, n_samples, seed,
                                        eval_device, say)
            rows.append(_run_row(variant, seed, metrics, budget))
            features[(name, seed)] = run_dir / "features.npz"
    _add_ratios(rows, features, budget.n_boot)
    summary = summarise(rows)
    csv_path = write_csv(results / f"ablation_{budget.name}.csv", rows, RUN_COLUMNS)
    summary_path = write_csv(results / f"ablation_{budget.name}_summary.csv", summary, SUMMARY_COLUMNS)
    figure_path = results / f"ablation_{budget.name}.png"
    figure = plot_ablation(summary, rows, title=f"preset {budget.name}")
    atomic_write(figure_path, lambda handle: figure.savefig(handle, format="png"), fsync=False)
    plt.close(figure)
    return AblationResult(budget.name, rows, summary, csv_path, summary_path, figure_path)


# ----------------------------------------------------------------------------- reporting


def format_table(summary: list[dict[str, Any]]) -> str:
    """The summary as a text table: measured FID (interval), its floor, ratio to full vs the paper's."""
    header = (f"{'model':26} {'steps':>6} {'FID':>9} {'95% interval':>19} {'floor':>8} "
              f"{'ratio':>6} {'ratio interval':>15} {'paper':>7} {'ratio':>6}")
    lines = [header, "-" * len(header)]
    for r in summary:
        seeds = f" x{r['n_seeds']}" if r["n_seeds"] > 1 else ""
        fid_ci = f"[{r['fid_low']:.3g}, {r['fid_high']:.3g}]"
        ratio_ci = f"[{r['ratio_low']:.2f}, {r['ratio_high']:.2f}]"
        lines.append(f"{r['label'] + seeds:26} {r['steps']:>6} {r['fid']:9.3g} {fid_ci:>19} "
                     f"{r['fid_real_floor']:8.3g} {r['ratio_to_full']:6.2f} {ratio_ci:>15} "
                     f"{r['paper_fid']:7.2f} {r['paper_ratio']:6.2f}")
    return "\n".join(lines)


def compare_with_paper(summary: list[dict[str, Any]]) -> dict[str, Any]:
    """How well the measured FID ORDER matches the paper's: Kendall's tau over the variants, and
    the pairs ordered as in the paper ("agree"), the other way ("disagree") or not resolved.

    A pair with the full model is resolved when the other variant's paired ratio interval
    excludes 1; any other pair when the two FID intervals do not overlap.
    """
    from scipy.stats import kendalltau

    agree, disagree, unresolved = [], [], []
    for i, a in enumerate(summary):
        for b in summary[i + 1:]:
            other = b if a["variant"] == REFERENCE else a if b["variant"] == REFERENCE else None
            if other is not None and math.isfinite(other["ratio_low"]) and math.isfinite(other["ratio_high"]):
                resolved = other["ratio_low"] > 1 or other["ratio_high"] < 1
            else:
                resolved = a["fid_high"] < b["fid_low"] or b["fid_high"] < a["fid_low"]
            pair = (a["variant"], b["variant"])
            if not resolved:
                unresolved.append(pair)
            elif (a["fid"] < b["fid"]) == (a["paper_fid"] < b["paper_fid"]):
                agree.append(pair)
            else:
                disagree.append(pair)
    tau = (kendalltau([r["fid"] for r in summary], [r["paper_fid"] for r in summary]).statistic
           if len(summary) > 1 else float("nan"))
    return {"kendall_tau": float(tau), "agree": agree, "disagree": disagree, "unresolved": unresolved}


def plot_ablation(summary: list[dict[str, Any]], rows: list[dict[str, Any]] = (), title: str | None = None) -> Figure:
    """Two panels: measured FID per variant with its interval, the real floor and (given the
    per-run ``rows``) one dot per seed; and FID / FID(full), measured with its interval, next to
    the paper's."""
    labels = [r["label"] for r in summary]
    y = np.arange(len(summary))
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 0.45 * len(summary) + 1.8), dpi=100, sharey=True,
                                      layout="constrained")
    fids = np.array([r["fid"] for r in summary])
    err = np.array([[r["fid"] - r["fid_low"] for r in summary], [r["fid_high"] - r["fid"] for r in summary]])
    left.barh(y, fids, xerr=err, color="#4c72b0", capsize=3)
    position = {r["variant"]: i for i, r in enumerate(summary)}
    seeds = [(r["fid"], position[r["variant"]]) for r in rows if r["variant"] in position]
    if len(seeds) > len(summary):  # several seeds: show each
        left.plot(*zip(*seeds), "o", ms=3, color="k", label="one seed")
    floor = np.nanmean([r["fid_real_floor"] for r in summary])
    left.axvline(floor, color="k", ls="--", lw=1, label=f"real data at this count ({floor:.3g})")
    left.set_yticks(y, labels)
    left.invert_yaxis()
    left.set_xlabel("FID (this repository's classifier; lower is better)")
    left.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncols=2, fontsize=8, frameon=False)

    ratios = np.array([r["ratio_to_full"] for r in summary], float)
    right.plot([r["paper_ratio"] for r in summary], y + 0.15, "D", color="#888888", label="paper (Tables 2-3)")
    shown = np.isfinite(ratios)
    if shown.any():
        low = np.array([r["ratio_low"] for r in summary], float)
        high = np.array([r["ratio_high"] for r in summary], float)
        right.errorbar(ratios[shown], y[shown] - 0.15, xerr=[(ratios - low)[shown], (high - ratios)[shown]],
                       fmt="o", color="#dd8452", capsize=3, label="measured, 95% interval")
    right.axvline(1.0, color="k", lw=1)
    right.set_xscale("log")
    right.xaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    right.xaxis.set_major_formatter(ScalarFormatter())
    right.xaxis.set_minor_formatter(NullFormatter())
    right.set_xlabel("FID / FID(full model), log scale")
    right.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncols=2, fontsize=8, frameon=False)
    if title:
        fig.suptitle(f"Tables 2-3 reproduced ({title})")
    return fig
