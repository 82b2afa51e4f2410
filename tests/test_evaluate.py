"""smlib.evaluate: generating windows with matched labels, evaluate_model and the evaluate CLI."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import smlib.classifiers
import smlib.evaluate as E
import smlib.train as T
from smlib.classifiers import Classifiers, load_classifiers
from smlib.cli import main
from smlib.data import PreparedData
from smlib.diffusion import Diffusion
from smlib.errors import CheckpointError, EvaluationError
from smlib.metrics import fid
from smlib.models import Denoiser, ModelConfig
from smlib.recipe import TrainConfig
from smlib.runs import Run, load_run

TINY = ModelConfig(width=16, width_mult=(1, 2), attention_levels=(), mid_attention=False, n_heads=2,
                   cond_dim=32, head_width=16, norm_groups=8, disc_width=16)


@pytest.fixture(scope="module")
def tiny_run(xia: PreparedData, tmp_path_factory) -> Path:
    """A real (2-step) training run: randomly initialised for all practical purposes."""
    cfg = TrainConfig(model=TINY, batch_size=8, max_steps=2, checkpoint_every=2, log_every=1, seed=3,
                      device="cpu")
    out = tmp_path_factory.mktemp("run")
    T.train(cfg, xia, out, progress=False)
    return out


def test_matched_labels_follow_the_held_out_distribution():
    styles, contents = np.array([0, 0, 1, 2]), np.array([3, 3, 4, 5])
    s, c = E.matched_labels(styles, contents, 4)
    assert s.tolist() == [0, 0, 1, 2] and c.tolist() == [3, 3, 4, 5]
    s, c = E.matched_labels(styles, contents, 10, seed=1)
    pairs = list(zip(s.tolist(), c.tolist()))
    assert pairs.count((0, 3)) in (4, 5) and pairs.count((1, 4)) in (2, 3) and len(pairs) == 10


def test_evaluate_model_end_to_end(tiny_run: Path, xia: PreparedData, classifiers: Classifiers, tmp_path: Path):
    run = load_run(tiny_run)
    dump = tmp_path / "features.npz"
    metrics = E.evaluate_model(run, xia, classifiers, n_samples=40, sampling_steps=4, seed=1, n_boot=20,
                               features_path=dump, windows="all")
    json.dumps(metrics, allow_nan=False)
    for key in ("fid", "fid_real_floor", "style_fid", "kid", "content_accuracy", "style_accuracy",
                "content_accuracy_real", "diversity", "multimodality", "foot_skating", "foot_skating_real",
                "jitter", "jitter_ratio", "quat_norm_mean", "nn_train_generated", "nn_train_real",
                "root_speed", "root_speed_real"):
        assert np.isfinite(metrics[key]), key
    assert metrics["n_generated"] == 40 and metrics["n_heldout"] == len(xia.heldout)
    assert metrics["fid_ci95"][0] < metrics["fid"] < metrics["fid_ci95"][1]
    assert metrics["fid"] > 3 * metrics["fid_real_floor"]  # an untrained model is far from real data
    assert metrics["content_accuracy_real"] == classifiers.report["heldout_content_accuracy"]
    features = np.load(dump)
    assert features["generated"].shape == (40, 256) and features["real"].shape == (len(xia.heldout), 256)
    assert fid(features["real"], features["generated"]) == pytest.approx(metrics["fid"], rel=1e-12)
    # the real floors draw TRAINING windows (at the generated count, or label-matched) against the held-out ones
    from smlib.metrics import matched_real_floor, real_floor

    train_features = dict(zip(("", "style_"), classifiers.features(xia.train.windows)))
    labels = ((xia.train.styles, xia.train.contents), (xia.heldout.styles, xia.heldout.contents))
    for prefix, real in (("", features["real"]), ("style_", features["real_style"])):
        floor, _ = real_floor(train_features[prefix], real, 40, seed=1)
        matched, _ = matched_real_floor(train_features[prefix], real, *labels, seed=1)
        assert metrics[f"{prefix}fid_real_floor"] == pytest.approx(floor, rel=1e-9), prefix
        assert metrics[f"{prefix}fid_real_floor_matched"] == pytest.approx(matched, rel=1e-9), prefix
    again = E.evaluate_model(run, xia, classifiers, n_samples=40, sampling_steps=4, seed=1, n_boot=20, windows="all")
    assert again["fid"] == metrics["fid"]  # seeded


def test_generate_windows_of_a_model_without_heads(xia: PreparedData):
    cfg = dataclasses.replace(TINY, multitask=False, n_channels=len(xia.normalizer.active) + 4)
    torch.manual_seed(0)
    run = Run(model=Denoiser(cfg).eval(), diffusion=Diffusion(), normalizer=xia.normalizer,
                config=TrainConfig(model=cfg), step=0, history={}, data_hash=xia.data_hash, path=Path("x"))
    gen = E.generate_windows(run, np.array([0, 1, 2]), np.array([0, 1, 2]), sampling_steps=3)
    assert gen.raw.shape == (3, 32, 132) and gen.contacts_from == "rule"
    assert set(np.unique(gen.raw[..., 128:])) <= {0.0, 1.0}


def test_evaluate_rejects_bad_requests(tiny_run: Path, xia: PreparedData, classifiers: Classifiers):
    run = load_run(tiny_run)
    with pytest.raises(EvaluationError, match="at least 2 generated"):
        E.evaluate_model(run, xia, classifiers, n_samples=1, sampling_steps=2)
    with pytest.raises(EvaluationError, match="unknown sampler 'plms'"):
        E.evaluate_model(run, xia, classifiers, n_samples=4, sampler="plms")
    stranger = dataclasses.replace(classifiers, data_hash="f" * 64)
    with pytest.raises(CheckpointError, match="classifiers were trained on data ffffffffffff"):
        E.evaluate_model(run, xia, stranger, n_samples=4, sampling_steps=2)


def test_cli_writes_metrics_and_trains_missing_classifiers(tiny_run: Path, xia: PreparedData, tmp_path: Path,
                                                           capsys, monkeypatch):
    monkeypatch.setattr(smlib.classifiers, "classifier_steps", lambda: 3)  # the real budget is tested above
    npz = xia.save(tmp_path / "data.npz")
    out, dump, cls = tmp_path / "metrics.json", tmp_path / "features.npz", tmp_path / "new" / "classifiers.pt"
    code = main(["evaluate", "--checkpoint", str(tiny_run), "--data", str(npz), "--out", str(out),
                 "--n-samples", "24", "--sampling-steps", "3", "--classifiers", str(cls), "--dump-features", str(dump)])
    assert code == 0
    text = capsys.readouterr().out
    assert "training them" in text and "FID (content features" in text
    metrics = json.loads(out.read_text())
    features = np.load(dump)
    assert fid(features["real"], features["generated"]) == pytest.approx(metrics["fid"], rel=1e-12)
    assert cls.is_file() and load_classifiers(cls, xia).data_hash == xia.data_hash


def test_cli_reports_a_missing_checkpoint(tmp_path: Path, capsys):
    assert main(["evaluate", "--checkpoint", str(tmp_path / "nothing"), "--out", str(tmp_path / "m.json")]) == 1
    assert "nothing" in capsys.readouterr().err and not (tmp_path / "m.json").exists()



def test_evaluate_transfer_keeps_the_root_and_scores_every_clip_and_style(tiny_run: Path, xia: PreparedData,
                                                                          classifiers: Classifiers):
    run = load_run(tiny_run)
    result = E.evaluate_transfer(run, xia, classifiers, t0s=(0.1,), methods=("sdedit",), sampling_steps=3,
                                 say=lambda *a: None)
    n_clips = int((xia.clip_split == "heldout").sum())
    (row,) = result["rows"]
    assert row["n"] == 8 * n_clips == len(result["clips"])
    assert row["root_path_error"] == 0.0  # the source's path is kept exactly
    assert 0 <= row["style_accuracy"] <= 1 and 0 <= row["contact_f1"] <= 1
    assert sum(r["same_style"] for r in result["clips"]) == n_clips
    assert np.isfinite(row["same_pose_ratio"]) and row["foot_skating_source"] > 0
    assert 0 <= result["style_accuracy_real"] <= 1
    cleaned = E.evaluate_transfer(run, xia, classifiers, t0s=(0.1,), methods=("sdedit",), sampling_steps=3,
                                  keep_contacts=True, cleanup=True, say=lambda *a: None)
    # the clean-up pins the feet where the source's were down: the footfalls follow the source
    assert cleaned["rows"][0]["contact_f1"] > row["contact_f1"]
    assert cleaned["rows"][0]["foot_skating"] < row["foot_skating"]
    assert "the real source clips" in E.format_transfer(cleaned)


#: How far a fresh evaluate of the packaged model may lie from the committed numbers. Measured
#: (0.2.0's model; 2-core x86-64 Xeon): 0 between 4 runs in one process at 1 and 2 torch threads,
#: bit for bit; against the committed file, written on another machine, at most 1.1e-7 relative
#: for the values (style FID) and 1.8e-6 for the interval ends (style FID's upper end; KID's,
#: near 0: 1.35e-6 relative, 3.5e-8 absolute), as a second 2-core x86 machine found for KID. The
#: tolerance is about 50x the largest of these, for CPUs further away (other SIMD, other OS);
#: a change of the model, the sampler or the protocol moves these numbers by 1e-3 or more.
HEADLINE_REL, HEADLINE_ABS = 1e-4, 1e-6


def test_the_committed_headline_numbers_are_what_the_pretrained_model_gives(xia: PreparedData):
    """results/pretrained_cpu_metrics.json is reproduced by evaluating the packaged model afresh."""
    committed = json.loads((Path(__file__).resolve().parent.parent / "results" / "pretrained_cpu_metrics.json")
                           .read_text())
    run = load_run()
    metrics = E.evaluate_model(run, xia, None, sampling_steps=committed["sampling_steps"], seed=committed["seed"],
                               final_timestep=committed["final_timestep"], n_boot=200, say=lambda *a: None)
    assert metrics["n_generated"] == committed["n_generated"] and metrics["data_hash"] == committed["data_hash"]
    for key in ("fid", "style_fid", "jitter", "foot_skating", "nn_train_ratio", "quat_norm_abs_error", "root_speed"):
        assert metrics[key] == pytest.approx(committed[key], rel=HEADLINE_REL), key
    for key in ("content_accuracy", "style_accuracy"):  # counts of 54 windows: one window is 0.0185
        assert metrics[key] == pytest.approx(committed[key], abs=0.02), key
    for key in [k for k in committed if k.endswith("_ci95")]:  # the committed run used 200 replicates
        assert metrics[key] == pytest.approx(committed[key], rel=HEADLINE_REL, abs=HEADLINE_ABS), key


def test_ratio_intervals_are_exact_where_every_replicate_has_the_same_ratio():
    """Generated = real scaled by 2 (positions) and by 0.5 (nearest distances): every whole-clip
    replicate has the same ratios, so the intervals collapse onto them."""
    rng = np.random.default_rng(0)
    positions = rng.normal(size=(12, 32, 31, 3)).cumsum(1)
    contacts = (rng.random((12, 32, 4)) > 0.4).astype(float)
    nn = rng.random(12) + 1.0
    clips = np.repeat(np.arange(4), 3)
    real = {"positions": positions, "contacts": contacts, "nn": nn}
    gen = {"positions": 2 * positions, "contacts": contacts, "nn": 0.5 * nn}
    intervals = E._ratio_intervals(gen, real, (clips, clips), n_boot=50, seed=0)
    assert intervals["jitter_ratio_ci95"] == pytest.approx([2.0, 2.0])
    assert intervals["foot_skating_ratio_ci95"] == pytest.approx([2.0, 2.0])
    assert intervals["nn_train_ratio_ci95"] == pytest.approx([0.5, 0.5])
    noisy = {**gen, "nn": gen["nn"] * rng.uniform(0.5, 1.5, 12)}
    low, high = E._ratio_intervals(noisy, real, (clips, clips), n_boot=50, seed=0)["nn_train_ratio_ci95"]
    assert low < noisy["nn"].mean() / nn.mean() < high


def test_evaluate_clips_scores_a_labelled_folder_and_names_what_it_skipped(tiny_run: Path, xia: PreparedData,
                                                                           classifiers: Classifiers, bvh_dir: Path,
                                                                           tmp_path: Path):
    from smlib.bvh import read_bvh, write_bvh
    from smlib.editing import Familiarity

    folder = tmp_path / "mine"
    folder.mkdir()
    write_bvh(folder / "walk_at_30.bvh", read_bvh(bvh_dir / "neutral_01_000.bvh").downsample(4))
    (folder / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n")
    (folder / "labels.csv").write_text("file,style,content\nwalk_at_30.bvh,neutral,walk\nbroken.bvh,old,run\n")
    run = load_run(tiny_run)
    result = E.evaluate_clips(run, folder, classifiers, sampling_steps=3, familiarity=Familiarity.fit(run, xia),
                              say=lambda *a: None)
    (row,) = result["clips"]
    assert row["file"] == "walk_at_30.bvh" and "82 at 30 fps" in row["read"] and row["warned"] is False
    assert [s["file"] for s in result["skipped"]] == ["broken.bvh"] and "broken.bvh" in result["skipped"][0]["error"]
    summary = result["summary"]
    assert summary["n_results"] == 8 and summary["root_path_error"] == 0.0  # the path is kept
    assert summary["toe_min_lowest"] >= -1e-6 and summary["below_floor"] == 0.0  # results stand on the floor
    assert 0 <= summary["style_accuracy"] <= 1 and 0 <= summary["contact_f1"] <= 1
    assert "walk_at_30.bvh" in E.format_clips(result) and "skipped broken.bvh" in E.format_clips(result)
    ahead, source = np.sin(np.arange(60) / 3.0), np.sin((np.arange(60) - 4) / 3.0)  # 4 frames ahead of its source
    lag, correlation = E.timing(ahead, source)
    assert lag == 4 and correlation == pytest.approx(np.corrcoef(ahead, source)[0, 1], abs=0.05)


def test_cli_evaluate_transfer_clips_writes_the_scores(tiny_run: Path, xia: PreparedData, classifiers: Classifiers,
                                                       bvh_dir: Path, tmp_path: Path, capsys):
    import shutil

    folder = tmp_path / "mine"
    folder.mkdir()
    shutil.copy(bvh_dir / "old_13_000.bvh", folder / "take.bvh")
    (folder / "labels.csv").write_text("file,style,content\ntake.bvh,old,walk\n")
    npz, out = xia.save(tmp_path / "data.npz"), tmp_path / "clips.json"
    classifiers.save(tmp_path / "classifiers.pt")
    common = ["evaluate", "--checkpoint", str(tiny_run), "--data", str(npz), "--classifiers",
              str(tmp_path / "classifiers.pt"), "--sampling-steps", "2", "--out", str(out)]
    assert main([*common, "--transfer", "--clips", str(folder)]) == 0
    assert "take.bvh" in capsys.readouterr().out
    assert json.loads(out.read_text())["summary"]["n_results"] == 8
    assert main([*common, "--clips", str(folder)]) == 1
    assert "--clips scores style transfer: add --transfer" in capsys.readouterr().err
