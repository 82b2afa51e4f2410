"""Sampling code paths on a tiny randomly initialised run (the real checkpoint is tested in notebook 06)."""

import dataclasses

import numpy as np
import pytest
import torch

from smlib import editing, sampling, xia
from smlib.bvh import read_bvh
from smlib.cli import main
from smlib.diffusion import Diffusion
from smlib.features import motion_to_features
from smlib.errors import SmlibError
from smlib.normalize import Normalizer
from smlib.postprocess import remove_foot_skating
from smlib.files import to_storable
from smlib.runs import CHECKPOINT_FORMAT, Run, save_checkpoint
from smlib.skeleton import UNIT_SCALES
from smlib.windows import make_windows
from tiny import tiny_run

SOURCE = "neutral_01_000.bvh"


@pytest.fixture(scope="module")
def run(clips):
    return tiny_run(Normalizer.fit(np.concatenate([make_windows(c) for c in clips.values()])))


def test_labels_parse_names_ids_lists_and_all():
    assert xia.parse_labels("all", ("a", "b", "c"), "style") == [0, 1, 2]
    assert xia.parse_labels("c,a", ("a", "b", "c"), "style") == [2, 0]
    assert xia.parse_labels(["b", 2], ("a", "b", "c"), "style") == [1, 2]
    with pytest.raises(SmlibError, match="unknown style 'happy'; valid styles: angry, childlike"):
        xia.grid_labels("happy", "walk")
    with pytest.raises(SmlibError, match="valid contents: walk, run, jump, kick, punch, trans"):
        xia.grid_labels("old", "dance")
    styles, contents = xia.grid_labels("all", "walk,run", n=2)
    assert len(styles) == 32 and styles[:4].tolist() == [0, 0, 0, 0] and contents[:4].tolist() == [0, 0, 1, 1]


def test_generate_the_whole_grid_in_one_batch(run, monkeypatch):
    calls = []
    original = run.model.forward
    monkeypatch.setattr(run.model, "forward", lambda x, t, **kw: calls.append(x.shape[0]) or original(x, t, **kw))
    features = sampling.generate(run, "all", "all", 1, sampling_steps=4, seed=3)
    assert features.shape == (48, 32, 132) and np.isfinite(features).all()
    assert calls == [48] * 4  # one network call per DDIM step, all 48 clips together
    quats = features[..., :124].reshape(48, 32, 31, 4)
    assert np.allclose(np.linalg.norm(quats, axis=-1), 1)
    assert set(np.unique(features[..., 128:])) <= {0.0, 1.0}
    assert np.allclose(quats[..., 16, :], run.normalizer.mean[64:68] / np.linalg.norm(run.normalizer.mean[64:68]))


def test_generate_is_seeded_and_labels_change_the_output(run):
    a = sampling.generate(run, "old", "walk", 2, sampling_steps=3, seed=1)
    assert np.array_equal(a, sampling.generate(run, "old", "walk", 2, sampling_steps=3, seed=1))
    assert not np.allclose(a, sampling.generate(run, "old", "walk", 2, sampling_steps=3, seed=2))
    assert not np.allclose(a[0], a[1])  # two clips of one pair differ
    noise = torch.randn(1, 104, 32, generator=torch.Generator().manual_seed(0)).expand(2, -1, -1)
    same_noise = sampling.generate(run, ["old", "sexy"], "walk", 1, sampling_steps=3, noise=noise)
    assert not np.allclose(same_noise[0], same_noise[1])
    longer = sampling.generate(run, "old", "walk", 1, sampling_steps=2, length=50, sampler="ddim")
    assert longer.shape == (1, 50, 132)
    guided = sampling.generate(run, "old", "walk", 2, sampling_steps=3, seed=1, guidance=2.0)
    assert guided.shape == a.shape and not np.allclose(guided, a)
    with pytest.raises(SmlibError, match="noise has shape"):
        sampling.generate(run, "old", "walk", 1, noise=torch.zeros(2, 104, 32))


def test_ddpm_sampler_is_seeded_too(run):
    short = dataclasses.replace(run, diffusion=Diffusion("linear", 40))  # a 40-step chain keeps DDPM quick
    a = sampling.generate(short, "angry", "kick", 2, sampler="ddpm", seed=5, length=16)
    assert a.shape == (2, 16, 132)
    assert np.array_equal(a, sampling.generate(short, "angry", "kick", 2, sampler="ddpm", seed=5, length=16))
    assert not np.allclose(a, sampling.generate(short, "angry", "kick", 2, sampler="ddpm", seed=6, length=16))
    with pytest.raises(SmlibError, match="ddim, ddpm"):
        sampling.generate(short, "angry", "kick", sampler="euler")


def test_style_interpolation_ends_at_the_pure_styles(run):
    mixed = sampling.interpolate_styles(run, "neutral", "old", [0.0, 0.5, 1.0], "walk", sampling_steps=3, seed=4)
    noise = torch.randn((1, 104, 32), generator=torch.Generator().manual_seed(4)).expand(2, -1, -1)
    pure = sampling.generate(run, ["neutral", "old"], "walk", 1, sampling_steps=3, noise=noise)
    assert np.allclose(mixed[0], pure[0], atol=1e-5) and np.allclose(mixed[2], pure[1], atol=1e-5)
    assert not np.allclose(mixed[1], pure[0], atol=1e-3) and not np.allclose(mixed[1], pure[1], atol=1e-3)


def test_slerp_keeps_the_norm_of_gaussian_latents():
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(1, 104, 32, generator=g), torch.randn(1, 104, 32, generator=g)
    assert torch.allclose(sampling.slerp(a, b, 0.0), a) and torch.allclose(sampling.slerp(a, b, 1.0), b, atol=1e-5)
    middle = sampling.slerp(a, b, 0.5)
    assert abs(middle.norm() / a.norm() - 1) < 0.05  # a straight lerp would shrink it by ~1/sqrt(2)
    assert (0.5 * a + 0.5 * b).norm() / a.norm() < 0.8


def test_transfer_sdedit_and_inversion(run, bvh_dir, clips):
    path = bvh_dir / SOURCE
    out = editing.transfer(run, path, "all", t0=0.3, sampling_steps=10)
    assert out.shape == (8, 82, 132) and np.isfinite(out).all()
    assert not np.allclose(out[0], out[4])  # styles differ
    # t0 = 0 keeps the clip's rotations: one step at t = 0, where the noise is only 1% of a z-score
    kept = editing.transfer(run, clips["neutral_01_000"], "old", t0=0.0, sampling_steps=10, source_content="walk")
    q_in = clips["neutral_01_000"][:, :124].reshape(82, 31, 4)
    distance = lambda q: 1 - np.abs((q_in * q[:, :124].reshape(82, 31, 4)).sum(-1))
    # within ~5 degrees: 82 frames are two transfer windows, and the join smoothing carries the
    # step's noise a few frames on (one window: ~3 degrees)
    assert distance(kept[0]).max() < 1e-3
    assert distance(out[3]).max() > 100 * distance(kept[0]).max()
    inverted = editing.transfer(run, path, ["old", "proud"], t0=0.5, method="inversion", sampling_steps=10)
    assert inverted.shape == (2, 82, 132)
    assert np.array_equal(inverted, editing.transfer(run, path, ["old", "proud"], t0=0.5, method="inversion", sampling_steps=10))
    latent = sampling.invert(run, path, sampling_steps=10)
    assert latent.shape == (1, 104, 82)
    with pytest.raises(SmlibError, match="source_style"):
        editing.transfer(run, clips["neutral_01_000"], "old", method="inversion", source_content="walk")
    with pytest.raises(SmlibError, match="content"):
        editing.transfer(run, clips["neutral_01_000"], "old")
    with pytest.raises(SmlibError, match="sdedit, inversion"):
        editing.transfer(run, path, "old", method="magic")


def test_model_without_heads_diffuses_the_root_too(run):
    plain = tiny_run(run.normalizer, multitask=False)
    features = sampling.generate(plain, "old", "run", 2, sampling_steps=3)
    assert features.shape == (2, 32, 132) and (features[..., 128:] == 0).all()


def write_checkpoint(run: Run, folder) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    state = run.model.state_dict()
    save_checkpoint(folder / "checkpoint.pt", {
        "format_version": CHECKPOINT_FORMAT, "step": 0, "model": state, "ema": state, "config": run.config.to_dict(),
        "normalizer": to_storable(run.normalizer.to_dict()), "data_hash": "tiny", "data_split": "",
        "quaternion_signs": "continuous"})


def test_cli_writes_samples_bvh_and_gif(run, bvh_dir, tmp_path, capsys):
    from PIL import Image

    write_checkpoint(run, tmp_path / "run")
    out = tmp_path / "out"
    code = main(["sample", "--checkpoint", str(tmp_path / "run"), "--style", "old", "--content", "walk,run",
                 "--sampling-steps", "3", "--length", "16", "--out", str(out), "--bvh", "--gif", "--cleanup"])
    assert code == 0 and "wrote 2 clips" in capsys.readouterr().out
    saved = np.load(out / "samples.npz")
    assert saved["features"].shape == (2, 16, 132) and saved["contents"].tolist() == [0, 1]
    expected = sampling.generate(run, "old", "walk,run", 1, sampling_steps=3, length=16)
    assert np.allclose(saved["features"], expected, atol=1e-5)
    assert sorted(p.name for p in out.glob("*.bvh")) == ["old_run_00.bvh", "old_walk_00.bvh"]
    exported = read_bvh(out / "old_walk_00.bvh")
    assert exported.n_frames == 16
    assert np.allclose(exported.world_positions(), remove_foot_skating(expected[0]).world_positions(), atol=1e-3)
    with Image.open(out / "samples.gif") as gif:
        assert gif.n_frames == 16
    code = main(["sample", "--checkpoint", str(tmp_path / "run"), "--style", "proud", "--out", str(tmp_path / "t"),
                 "--transfer-from", str(bvh_dir / SOURCE), "--t0", "0.4", "--sampling-steps", "5", "--method", "inversion"])
    saved = np.load(tmp_path / "t" / "samples.npz")
    assert code == 0 and saved["features"].shape == (1, 82, 132) and saved["contents"].tolist() == [0]
    assert saved["names"].tolist() == ["neutral_01_000_to_proud"]
    code = main(["sample", "--checkpoint", str(tmp_path / "run"), "--style", "old", "--out", str(tmp_path / "i"),
                 "--transfer-from", str(bvh_dir / SOURCE), "--keep-start", "8", "--keep-end", "8", "--sampling-steps", "3"])
    saved = np.load(tmp_path / "i" / "samples.npz")
    source = motion_to_features(read_bvh(bvh_dir / SOURCE))
    assert code == 0 and saved["names"].tolist() == ["neutral_01_000_inbetween_old_00"]
    assert np.allclose(saved["features"][0, :8, :128], source[:8, :128], atol=1e-6)  # the kept frames are the clip's


def test_cli_rejects_unknown_labels_with_the_valid_names(run, tmp_path, capsys):
    write_checkpoint(run, tmp_path / "run")
    assert main(["sample", "--checkpoint", str(tmp_path / "run"), "--style", "grumpy", "--out", str(tmp_path / "o")]) == 1
    assert "valid styles: angry, childlike, depressed, neutral" in capsys.readouterr().err


def test_save_samples_and_write_outputs_take_plain_values(clips, tmp_path):
    features = np.stack([clips["neutral_01_000"][:16], clips["old_13_000"][:16]])  # [2, 16, 132]
    out = tmp_path / "plain"
    path = sampling.save_samples(out, features, np.array([3, 4]), np.array([0, 0]), ["a", "b"], seed=7,
                                 sampling_steps=3, sampler="ddim")
    saved = np.load(path)
    assert path == out / "samples.npz" and saved["features"].dtype == np.float32
    assert np.allclose(saved["features"], features, atol=1e-6) and saved["names"].tolist() == ["a", "b"]
    assert (int(saved["seed"]), int(saved["sampling_steps"]), str(saved["sampler"])) == (7, 3, "ddim")
    assert sampling.write_outputs(out, features, ["a", "b"]) == []  # nothing asked, nothing written
    written = sampling.write_outputs(out, features, ["a", "b"], bvh=True, units="m")
    assert written == [out / "a.bvh", out / "b.bvh"] and sorted(p.name for p in out.iterdir()) == [
        "a.bvh", "b.bvh", "samples.npz"]
    native = sampling.write_outputs(tmp_path / "native", features, ["a", "b"], bvh=True)  # a new folder
    metres = read_bvh(written[0]).world_positions()
    assert np.allclose(read_bvh(native[0]).world_positions() * UNIT_SCALES["m"], metres, atol=1e-4)
