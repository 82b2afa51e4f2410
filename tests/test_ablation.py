"""The ablation study: variant configs, budgets, ratio intervals, and the quick study end to end
(tables, chart, one shared classifier, resume and skip) on the real 56-file data."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from smlib import ablation as A
from smlib import losses
from smlib.cli import main
from smlib.data import PreparedData
from smlib.errors import CheckpointError, SmlibError
from smlib.metrics import fid
from smlib.diffusion import Diffusion
from smlib.models import Denoiser
from smlib.train import active_terms
from smlib.runs import load_checkpoint

ALL_TERMS = ["noise", "root", "foot", "velocity", "acceleration", "foot_skate", "adversarial"]


def flat(values: dict, prefix: str = "") -> dict:
    """A nested config dict as ``{"losses.use_foot": False, ...}``."""
    out = {}
    for key, value in values.items():
        if isinstance(value, dict):
            out |= flat(value, f"{prefix}{key}.")
        else:
            out[f"{prefix}{key}"] = value
    return out


def config_changes(name: str) -> dict:
    """The settings in which ``name``'s config differs from the full model's."""
    full, other = flat(A.variant_config("full", "cpu").to_dict()), flat(A.variant_config(name, "cpu").to_dict())
    return {k: other[k] for k in full if full[k] != other[k]}


# ----------------------------------------------------------------------------- variants and budgets


def test_each_variant_changes_exactly_its_part_of_the_full_model():
    assert list(A.VARIANTS) == ["full", "no_foot", "no_root", "no_physical", "no_disc", "ddpm", "findlay"]
    assert list(A.VARIANTS) == list(losses.ABLATIONS)  # the table's rows are exactly the switch sets
    assert active_terms(A.variant_config("full", "cpu")) == ALL_TERMS
    assert config_changes("no_foot") == {"losses.use_foot": False}
    assert config_changes("no_root") == {"losses.use_root": False}
    assert config_changes("no_physical") == {"losses.use_physical": False}
    assert config_changes("no_disc") == {"losses.use_discriminator": False}
    for name, dropped in [("no_foot", {"foot"}), ("no_root", {"root"}), ("no_disc", {"adversarial"}),
                          ("no_physical", {"velocity", "acceleration", "foot_skate"})]:
        assert active_terms(A.variant_config(name, "cpu")) == [t for t in ALL_TERMS if t not in dropped]

    ddpm = A.variant_config("ddpm", "cpu")  # plain DDPM: no heads, no discriminator, noise loss only
    assert not ddpm.model.multitask and active_terms(ddpm) == ["noise"]
    assert not any(ddpm.losses.enabled(t) for t in ("foot", "root", "velocity", "adversarial"))
    assert ddpm.model.attention_levels == A.variant_config("full", "cpu").model.attention_levels

    findlay = A.variant_config("findlay", "cpu")  # noise + adversarial, simpler network
    assert not findlay.model.multitask and findlay.model.attention_levels == ()
    assert active_terms(findlay) == ["noise", "adversarial"]
    assert {k: v for k, v in losses.ABLATIONS["findlay"].items()} == {
        k: getattr(findlay.losses, k) for k in losses.ABLATIONS["findlay"]}


def test_findlay_is_a_simpler_network_without_any_attention():
    findlay, ddpm = A.variant_config("findlay", "cpu"), A.variant_config("ddpm", "cpu")
    assert not findlay.model.mid_attention and findlay.model.attention_levels == ()
    sizes = [sum(p.numel() for p in Denoiser(cfg.model, Diffusion(cfg.schedule, cfg.num_timesteps)).parameters())
             for cfg in (findlay, ddpm)]
    assert sizes[0] < sizes[1]


def test_variant_config_follows_the_budget_and_seed():
    cfg = A.variant_config("no_root", "cpu", seed=3)
    assert cfg.seed == 3 and cfg.max_steps == A.BUDGETS["cpu"].max_steps and cfg.batch_size == 64
    quick = A.variant_config("no_root", "quick", max_steps=7, n_channels=50)
    assert quick.max_steps == 7 and quick.batch_size == A.BUDGETS["quick"].batch_size
    assert quick.model.n_channels == 50 and quick.checkpoint_every <= 7
    gpu = A.variant_config("full", "gpu")
    assert gpu.model.width > cfg.model.width and gpu.batch_size == 128  # Table 1's batch
    # every variant of one budget trains for the same steps with the same batch and optimiser
    same = {(c.max_steps, c.batch_size, c.lr, c.seed) for c in (A.variant_config(v, "cpu") for v in A.VARIANTS)}
    assert len(same) == 1


def test_budgets_fast_mode_and_bad_names(monkeypatch):
    monkeypatch.setenv("SMLIB_FAST", "1")
    assert A.effective_budget("gpu").name == "quick"
    monkeypatch.setenv("SMLIB_FAST", "0")
    assert A.effective_budget("gpu").name == "gpu" and A.effective_budget("cpu").max_steps == 3000
    with pytest.raises(SmlibError, match="valid presets: quick, cpu, gpu"):
        A.effective_budget("laptop")
    with pytest.raises(SmlibError, match="valid variants: full, no_foot"):
        A.variant_config("no_heads", "cpu")
    paper = {v.name: v.paper_fid for v in A.VARIANTS.values()}
    assert paper == {"full": 56.73, "no_foot": 74.68, "no_root": 118.20, "no_physical": 139.44,
                     "no_disc": 106.29, "ddpm": 198.67, "findlay": 158.47}


# ----------------------------------------------------------------------------- statistics


def test_ratio_interval_is_one_for_the_reference_and_brackets_a_worse_model():
    rng = np.random.default_rng(0)
    real, ref = rng.normal(size=(150, 6)), rng.normal(0.3, 1.0, size=(120, 6))
    assert A.ratio_interval(ref, ref, real, n_boot=50) == (1.0, 1.0, 1.0)
    worse = rng.normal(1.0, 1.0, size=(120, 6))
    ratio, low, high = A.ratio_interval(worse, ref, real, n_boot=100)
    assert ratio == pytest.approx(fid(worse, real) / fid(ref, real))
    assert 1.0 < low < ratio < high
    with pytest.raises(SmlibError, match="paired"):
        A.ratio_interval(worse[:10], ref, real)


def run_row(variant: str, seed: int, value: float) -> dict:
    return {"variant": variant, "label": A.VARIANTS[variant].label, "table": A.VARIANTS[variant].table,
            "seed": seed, "steps": 10, "train_seconds": 1.0, "fid": value, "fid_ci_low": value - 1,
            "fid_ci_high": value + 2, "fid_real_floor": 0.5, "kid": 0.1, "style_fid": 3.0,
            "content_accuracy": 0.5, "style_accuracy": 0.25, "foot_skating_ratio": 1.5, "jitter_ratio": 2.0,
            "ratio_to_full": value / 10, "ratio_ci_low": value / 10 - 0.1, "ratio_ci_high": value / 10 + 0.1,
            "paper_fid": A.VARIANTS[variant].paper_fid, "paper_ratio": A.VARIANTS[variant].paper_fid / 56.73}


def test_summary_over_seeds_and_the_comparison_with_the_paper():
    rows = [run_row("ddpm", 0, 30.0), run_row("full", 0, 10.0), run_row("full", 1, 12.0), run_row("ddpm", 1, 34.0),
            run_row("no_foot", 0, 11.5)]
    rows[-1] |= {"ratio_ci_low": 0.9, "ratio_ci_high": 1.3}  # no_foot vs full: not resolved
    summary = A.summarise(rows)
    assert [r["variant"] for r in summary] == ["full", "no_foot", "ddpm"]  # the VARIANTS order
    full = summary[0]
    assert full["n_seeds"] == 2 and full["fid"] == pytest.approx(11.0)
    assert full["fid_std"] == pytest.approx(np.std([10.0, 12.0], ddof=1))
    assert (full["fid_low"], full["fid_high"]) == (9.0, 14.0)  # the widest per-seed interval
    assert math.isnan(summary[1]["fid_std"])
    agreement = A.compare_with_paper(summary)
    assert agreement["kendall_tau"] == pytest.approx(1.0)
    assert agreement["agree"] == [("full", "ddpm"), ("no_foot", "ddpm")]  # ratio interval / no overlap
    assert agreement["unresolved"] == [("full", "no_foot")] and not agreement["disagree"]
    rows[-1] |= {"ratio_ci_low": 1.02}  # the paired interval now excludes 1, although the FID intervals overlap
    assert ("full", "no_foot") in A.compare_with_paper(A.summarise(rows))["agree"]
    text = A.format_table(summary)
    assert "Ours (full) x2" in text and "198.67" in text


# ----------------------------------------------------------------------------- the quick study


@pytest.fixture(scope="module")
def study(xia: PreparedData, tmp_path_factory) -> tuple[Path, list[str], A.AblationResult]:
    """The quick study of two variants, first stopped at 2 steps, then run to the budget's 4."""
    out, messages = tmp_path_factory.mktemp("ablation"), []
    A.run_ablation("quick", xia, out, variants=("full", "no_foot"), max_steps=2, progress=False,
                   say=messages.append)
    result = A.run_ablation("quick", xia, out, variants=("full", "no_foot"), progress=False, say=messages.append)
    return out, messages, result


def test_quick_study_writes_tables_and_chart_with_finite_numbers(study, xia):
    out, messages, result = study
    assert result.csv_path == out / "results" / "ablation_quick.csv"
    with open(result.csv_path, newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == A.RUN_COLUMNS
        rows = list(reader)
    assert [(r["variant"], r["seed"], r["steps"]) for r in rows] == [("full", "0", "4"), ("no_foot", "0", "4")]
    numeric = [c for c in A.RUN_COLUMNS if c not in ("variant", "label", "sampler")]
    for row in rows:
        values = {c: float(row[c]) for c in numeric}
        assert all(math.isfinite(v) for v in values.values()), row
        assert values["fid_ci_low"] <= values["fid"] <= values["fid_ci_high"]
        assert values["fid_real_floor"] > 0 and values["n_samples"] == A.BUDGETS["quick"].n_samples
    assert float(rows[0]["ratio_to_full"]) == 1.0 and float(rows[1]["paper_ratio"]) == pytest.approx(74.68 / 56.73)
    summary = A.read_csv(result.summary_path)
    assert [r["variant"] for r in summary] == ["full", "no_foot"] and summary[0]["n_seeds"] == 1
    assert list(summary[0]) == list(A.SUMMARY_COLUMNS)
    assert result.figure_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "w/o foot loss" in result.table()


def test_every_variant_is_judged_by_the_one_shared_classifier(study):
    out, messages, _ = study
    assert sorted(p.name for p in out.iterdir()) == ["classifiers.pt", "results", "runs"]
    assert sum("training the shared classifiers" in m for m in messages) == 1
    keys = [json.loads((out / "runs" / f"{v}-s0" / "metrics.json").read_text())["ablation_key"]
            for v in ("full", "no_foot")]
    assert keys[0]["classifiers_sha256"] == keys[1]["classifiers_sha256"]
    assert keys[0] == keys[1] and keys[0]["checkpoint_step"] == 4


def test_interrupted_runs_resume_and_finished_runs_are_skipped(study, xia):
    out, messages, first = study
    assert "full-s0: resuming at step 2 of 4" in messages and "no_foot-s0: resuming at step 2 of 4" in messages
    run_files = sorted((out / "runs").glob("*/*.*"))
    stamps = {p: p.stat().st_mtime_ns for p in run_files}
    again = []
    second = A.run_ablation("quick", xia, out, variants=("full", "no_foot"), progress=False, say=again.append)
    assert again == ["full-s0: trained (4 steps), skipping", "no_foot-s0: trained (4 steps), skipping"]
    assert {p: p.stat().st_mtime_ns for p in run_files} == stamps  # nothing retrained or re-evaluated
    assert second.rows == first.rows
    assert load_checkpoint(out / "runs" / "full-s0")["step"] == 4


def test_a_run_folder_from_another_protocol_is_refused(study, xia):
    out, _, _ = study
    other = dataclasses.replace(A.BUDGETS["quick"], batch_size=8)
    with pytest.raises(CheckpointError, match="batch_size"):
        A.run_ablation(other, xia, out, variants=("full",), progress=False, say=lambda m: None)
    with pytest.raises(SmlibError, match="must not repeat"):
        A.run_ablation("quick", xia, out, variants=("full", "full"), progress=False)


def test_cli_prints_the_table(study, bvh_dir, capsys):
    out, _, _ = study
    code = main(["ablate", "--preset", "quick", "--data", str(bvh_dir), "--out", str(out), "--variants",
                 "full", "no_foot", "--quiet"])
    printed = capsys.readouterr().out
    assert code == 0 and "Ours (full)" in printed and "Kendall tau" in printed
    assert main(["ablate", "--preset", "quick", "--data", str(bvh_dir), "--out", str(out), "--max-steps",
                 "0", "--quiet"]) == 1


def test_baselines_without_heads_are_trained_and_scored(study, xia, tmp_path):
    out, _, _ = study
    (tmp_path / "classifiers.pt").write_bytes((out / "classifiers.pt").read_bytes())  # judged alike
    messages = []
    result = A.run_ablation("quick", xia, tmp_path, variants=("ddpm", "findlay"), max_steps=2, progress=False,
                            say=messages.append)
    assert not any("classifiers" in m for m in messages)
    for name in ("ddpm", "findlay"):
        state = load_checkpoint(tmp_path / "runs" / f"{name}-s0")
        assert state["config"]["model"]["n_channels"] == len(xia.normalizer.active) + 4  # root diffused too
        assert (state["disc"] is None) == (name == "ddpm")
    for row in result.rows:
        assert math.isfinite(row["fid"]) and math.isnan(row["ratio_to_full"])  # no full model to divide by
    assert result.figure_path.is_file()
