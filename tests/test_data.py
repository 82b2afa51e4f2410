"""smlib.data: preparing, saving, loading and caching the data; the Dataset; the prepare CLI."""

from __future__ import annotations

import math
import re
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from smlib import data as D
from smlib.cli import main as cli
from smlib.errors import BVHError, DataError
from smlib.windows import count_windows, make_windows
from smlib.xia import CONTENTS, parse_clip_name
from synthetic import synthetic_clip, synthetic_subset


@pytest.fixture(scope="module")
def prepared() -> D.PreparedData:
    names, clips = synthetic_subset()
    return D.PreparedData.from_clips(names, clips, data_hash="synthetic", source="synthetic")


def test_prepared_counts_follow_the_split_and_window_rule(prepared):
    assert prepared.split_rule == "rotation"
    lengths = np.array([len(c) for c in prepared.clips])
    counts = prepared.counts()
    assert counts["train"]["clips"] == 40 and counts["heldout"]["clips"] == 16
    for split, held in (("train", False), ("heldout", True)):
        expected = sum(count_windows(n) for n in lengths[prepared.clip_heldout == held])
        assert counts[split]["windows"] == expected
        assert sum(counts[split][c] for c in CONTENTS) == expected
    assert not set(prepared.train.clips) & set(prepared.heldout.clips)
    names = prepared.clip_names
    assert all(parse_clip_name(names[c] + ".bvh").style_label == s
               for c, s in zip(prepared.train.clips, prepared.train.styles))
    assert "heldout" in prepared.summary() and "rotation" in prepared.summary()


def test_dataset_items(prepared):
    dataset = prepared.dataset("train")
    assert len(dataset) == len(prepared.train)
    item = dataset[3]
    assert item["x"].shape == (128, 32) and item["x"].dtype == torch.float32
    assert item["contacts"].shape == (4, 32)
    assert set(item["contacts"].unique().tolist()) <= {0.0, 1.0}
    assert item["style"].dtype == torch.int64 and item["content"].dtype == torch.int64
    expected = prepared.normalizer.normalize(prepared.train.windows[3, :, :128].T)
    assert np.allclose(item["x"].numpy(), expected, atol=1e-5)
    assert int(item["style"]) == prepared.train.styles[3]


def test_prepared_save_load_round_trip(prepared, tmp_path):
    path = prepared.save(tmp_path / "xia.npz")
    again = D.PreparedData.load(path)
    assert again.clip_names == prepared.clip_names and again.split_rule == "rotation"
    assert all(np.array_equal(a, b) for a, b in zip(again.clips, prepared.clips))
    for split in ("train", "heldout"):
        for key, value in vars(getattr(prepared, split)).items():
            assert np.array_equal(getattr(getattr(again, split), key), value)
    assert np.array_equal(again.normalizer.std, prepared.normalizer.std)
    assert again.data_hash == "synthetic" and not list(tmp_path.glob(".*.tmp*"))
    assert D.load_dataset(path).counts() == prepared.counts()


def test_bad_prepared_files_raise_data_errors(prepared, tmp_path):
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match="junk.npz: not a readable prepared"):
        D.PreparedData.load(tmp_path / "junk.npz")
    arrays = dict(np.load(prepared.save(tmp_path / "old.npz")))
    np.savez(tmp_path / "old.npz", **(arrays | {"format_version": np.asarray(0)}))
    with pytest.raises(DataError, match="old.npz: prepared with format version 0"):
        D.PreparedData.load(tmp_path / "old.npz")


def test_too_few_clips_and_bad_clips_raise(prepared):
    with pytest.raises(DataError, match="too few clips: 1 clip"):
        D.PreparedData.from_clips(["angry_01_000"], [synthetic_clip(40, 0)])
    with pytest.raises(DataError, match=r"angry_01_000: expected features \[T, 132\]"):
        D.PreparedData.from_clips(["angry_01_000", "old_01_000"], [np.zeros((5, 7))] * 2)



# -------------------------------------------------------------------- folders, zips, cache


def test_missing_or_empty_folders_say_how_to_get_the_data(tmp_path):
    for path in (tmp_path / "absent", tmp_path):
        with pytest.raises(DataError) as error:
            D.load_dataset(path, cache_dir=tmp_path / "cache")
        message = str(error.value)
        assert str(path) in message
        assert "smlib download --dest" in message and "SMLIB_DATA" in message and "mocap_xia.zip" in message


def test_a_misnamed_file_in_a_folder_is_named(tmp_path):
    (tmp_path / "angry_01_000.bvh").write_text("x")
    (tmp_path / "angry-walk.bvh").write_text("x")
    with pytest.raises(DataError, match="angry-walk.bvh"):
        D.load_dataset(tmp_path, cache_dir=tmp_path / "cache")


@pytest.fixture(scope="module")
def small_folder(bvh_dir, tmp_path_factory) -> Path:
    """14 real files: two styles, every content."""
    folder = tmp_path_factory.mktemp("xia14")
    for path in sorted(bvh_dir.glob("*.bvh")):
        if path.name.startswith(("angry_", "childlike_")):
            shutil.copy(path, folder / path.name)
    return folder


def test_prepare_a_real_folder_and_its_zip_agree(small_folder, tmp_path):
    data = D.prepare(small_folder, tmp_path / "small.npz", progress=False)
    assert data.data_hash == D.data_hash(small_folder) and data.source == small_folder.name
    assert len(data.clip_names) == 14 and data.split_rule == "rotation"
    archive = tmp_path / "mocap_xia.zip"
    with zipfile.ZipFile(archive, "w") as z:
        for path in sorted(small_folder.glob("*.bvh")):
            z.write(path, f"mocap_xia/{path.name}")
        z.writestr("mocap_xia/rest.bvh", "not a clip")
        z.writestr("__MACOSX/mocap_xia/._angry_13_000.bvh", "macOS metadata")
    zipped = D.prepare(archive, progress=False)
    assert zipped.data_hash == data.data_hash
    assert np.array_equal(zipped.train.windows, data.train.windows)
    again = D.load_dataset(tmp_path / "small.npz")
    assert np.array_equal(again.heldout.windows, data.heldout.windows)


def test_a_30_fps_folder_prepares_to_the_frames_of_its_120_fps_original(small_folder, tmp_path):
    from smlib.bvh import read_bvh, write_bvh

    folder = tmp_path / "at30"
    folder.mkdir()
    for path in sorted(small_folder.glob("*.bvh")):
        write_bvh(folder / path.name, read_bvh(path).downsample(4))
    original, at_30 = D.prepare(small_folder, progress=False), D.prepare(folder, progress=False)
    assert at_30.clip_names == original.clip_names
    assert [len(c) for c in at_30.clips] == [len(c) for c in original.clips]
    assert len(at_30.train) == len(original.train) and len(at_30.heldout) == len(original.heldout)
    for a, b in zip(at_30.clips, original.clips):
        np.testing.assert_allclose(a, b, atol=1e-4)


def test_load_dataset_caches_and_rebuilds_on_changed_inputs(small_folder, tmp_path):
    folder = tmp_path / "bvh"
    shutil.copytree(small_folder, folder)
    cache = tmp_path / "cache"
    first = D.load_dataset(folder, cache_dir=cache, progress=False)
    (cached,) = cache.glob("*.npz")
    stamp = cached.stat().st_mtime_ns
    assert D.load_dataset(folder, cache_dir=cache, progress=False).data_hash == first.data_hash
    assert cached.stat().st_mtime_ns == stamp  # served from the cache
    (folder / "childlike_22_000.bvh").unlink()
    second = D.load_dataset(folder, cache_dir=cache, progress=False)
    assert second.data_hash != first.data_hash and len(second.clip_names) == 13
    assert len(list(cache.glob("*.npz"))) == 2


def test_bvh_errors_name_the_file_folder_and_zip(small_folder, tmp_path):
    broken = (small_folder / "angry_13_000.bvh").read_text().replace("Frame Time", "Frame Tiem")
    folder = tmp_path / "bvh"
    folder.mkdir()
    (folder / "angry_13_000.bvh").write_text(broken)
    with pytest.raises(BVHError, match=re.escape(str(folder / "angry_13_000.bvh"))):
        D.prepare(folder, progress=False)
    archive = tmp_path / "broken.zip"
    with zipfile.ZipFile(archive, "w") as z:
        z.writestr("angry_13_000.bvh", broken)
    with pytest.raises(BVHError, match=re.escape(f"{archive}:angry_13_000.bvh")):
        D.prepare(archive, progress=False)


@pytest.fixture(scope="module")
def xia(bvh_dir, tmp_path_factory) -> D.PreparedData:
    return D.prepare(bvh_dir, tmp_path_factory.mktemp("xia") / "xia.npz", progress=False)


def test_the_public_subset(xia, bvh_dir):
    counts = xia.counts()
    assert (counts["train"]["clips"], counts["heldout"]["clips"]) == (40, 16)
    frames = {p.stem: int(re.search(r"Frames:\s*(\d+)", p.read_text()).group(1))
              for p in bvh_dir.glob("*.bvh")}
    assert [len(c) for c in xia.clips] == [math.ceil(frames[n] / 4) for n in xia.clip_names]
    for split, held in (("train", False), ("heldout", True)):
        lengths = [len(c) for c, h in zip(xia.clips, xia.clip_heldout) if h == held]
        assert counts[split]["windows"] == sum(map(count_windows, lengths))
        assert all(counts[split][c] > 0 for c in ("walk", "run", "jump", "kick", "punch"))
    assert (counts["train"]["windows"], counts["heldout"]["windows"]) == (191, 84)
    constant = xia.normalizer.constant
    assert constant[:124].sum() == 20 and not constant[124:].any()
    assert (np.flatnonzero(constant)[::4] // 4).tolist() == [16, 22, 23, 29, 30]
    assert len(xia.normalizer.active) == 104


def test_windows_have_continuous_quaternion_signs(xia):
    """Same rotations as the reference windows, no hemisphere jumps, and mean w >= 0 per track."""
    as_is = np.concatenate([make_windows(xia.clips[i]) for i in np.flatnonzero(~xia.clip_heldout)])
    q = xia.train.windows[..., :124].reshape(*as_is.shape[:2], 31, 4)
    q_ref = as_is[..., :124].reshape(q.shape)
    assert np.allclose(np.abs((q * q_ref).sum(-1)), 1.0, atol=1e-12)  # q = +-q_ref
    assert np.array_equal(xia.train.windows[..., 124:], as_is[..., 124:])
    assert ((q[:, 1:] * q[:, :-1]).sum(-1) >= 0).all()
    assert (q[..., 0].sum(1) >= 0).all()
    flips_before = ((q_ref[:, 1:] * q_ref[:, :-1]).sum(-1) < 0).sum()
    assert flips_before > 0  # the reference signs do jump on this data
    assert xia.normalizer.std[0] < 0.2 < np.std(as_is[..., 0])  # root w is no longer bimodal


def test_as_is_signs_keep_the_reference_windows(bvh_dir, tmp_path):
    data = D.load_dataset(bvh_dir, quaternion_signs="as_is", progress=False, cache_dir=tmp_path)
    assert data.quaternion_signs == "as_is"
    held = np.flatnonzero(data.clip_heldout)
    assert np.array_equal(data.heldout.windows, np.concatenate([make_windows(data.clips[i]) for i in held]))
    assert D.PreparedData.load(next(tmp_path.glob("*-as_is-*.npz"))).quaternion_signs == "as_is"
    with pytest.raises(DataError, match="quaternion_signs"):
        D.load_dataset(bvh_dir, quaternion_signs="canonical", cache_dir=tmp_path)


def test_cli_prepare_prints_the_counts(small_folder, tmp_path, capsys):
    out = tmp_path / "out.npz"
    assert cli(["prepare", "--data", str(small_folder), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert re.search(r"train\s+\d+\s+\d+", printed) and re.search(r"heldout\s+\d+\s+\d+", printed)
    assert D.PreparedData.load(out).counts()["heldout"]["clips"] == 4  # 2 walks, 1 run, 1 jump



def test_your_own_clips_named_by_a_labels_csv(small_folder, tmp_path, capsys):
    """Any file names, labelled by labels.csv: the same clips, features and split as the Xia names."""
    from smlib.xia import parse_clip_name

    folder = tmp_path / "my_clips"
    folder.mkdir()
    rows = ["file,style,content"]
    for i, path in enumerate(sorted(small_folder.glob("*.bvh"))):
        clip = parse_clip_name(path)
        name = f"take{i:02d}_{clip.content}.bvh"
        shutil.copy(path, folder / name)
        rows.append(f"{name},{clip.style},{clip.content}")
    (folder / "labels.csv").write_text("\n".join(rows) + "\n")
    mine, xia = D.prepare(folder, progress=False), D.prepare(small_folder, progress=False)
    assert mine.clip_names == xia.clip_names and mine.split_name == xia.split_name
    assert np.array_equal(mine.train.windows, xia.train.windows)
    assert mine.data_hash != xia.data_hash
    (folder / "extra.bvh").write_bytes((small_folder / "angry_13_000.bvh").read_bytes())
    with pytest.raises(DataError, match="does not list extra.bvh"):
        D.prepare(folder, progress=False)
    (folder / "extra.bvh").unlink()
    (folder / "labels.csv").write_text("\n".join(rows[:3] + ["take99.bvh,angry,walk"]) + "\n")
    with pytest.raises(DataError, match=r"labels.csv:4: take99.bvh: no such file"):
        D.prepare(folder, progress=False)
    (folder / "labels.csv").write_text("\n".join(rows[:2] + [rows[2].replace("angry", "happy")]) + "\n")
    with pytest.raises(DataError, match=r"labels.csv:3: unknown style 'happy'"):
        D.prepare(folder, progress=False)


def test_a_clip_on_another_skeleton_names_the_joints_expected(small_folder, tmp_path):
    text = (small_folder / "angry_13_000.bvh").read_text().replace("LeftUpLeg", "LeftThigh")
    folder = tmp_path / "other"
    folder.mkdir()
    (folder / "angry_13_000.bvh").write_text(text)
    with pytest.raises(BVHError, match=r"angry_13_000.bvh: not the CMU topology .* lacks the joints LeftUpLeg"):
        D.prepare(folder, progress=False)


def test_the_normaliser_and_classifiers_see_only_training_windows(bvh_dir, tmp_path):
    """Validation and held-out windows never shape the statistics a model or a judge is fit on."""
    from smlib.classifiers import train_classifiers
    from smlib.normalize import Normalizer

    data = D.load_dataset(bvh_dir, validation=True, progress=False, cache_dir=tmp_path)
    assert len(data.validation) > 0 and len(data.heldout) > 0
    refit = Normalizer.fit(data.train.windows, data.normalizer.std_floor)
    np.testing.assert_array_equal(refit.mean, data.normalizer.mean)
    np.testing.assert_array_equal(refit.std, data.normalizer.std)
    everything = Normalizer.fit(np.concatenate([data.train.windows, data.validation.windows,
                                                data.heldout.windows]), data.normalizer.std_floor)
    assert not np.allclose(everything.mean, data.normalizer.mean)
    # the classifiers' own normaliser is the training windows' one
    classifiers = train_classifiers(data, steps=2, seed=0)
    np.testing.assert_array_equal(classifiers.normalizer.mean, data.normalizer.mean)
