"""smlib.data: names, windows, splits, normalisation, the Dataset and the prepared cache."""

from __future__ import annotations

import math
import random
import re
import shutil
import zipfile
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch

from smlib import data as D
from smlib.cli import main as cli
from smlib.download import checksums
from smlib.errors import BVHError, DataError

SUBSET = sorted(checksums())  # the 56 public file names


def synthetic_clip(n_frames: int, seed: int) -> np.ndarray:
    """Plausible raw features [T, 132]: unit quaternions (5 identity joints), root, 0/1 contacts."""
    rng = np.random.default_rng(seed)
    quats = np.cumsum(rng.normal(0, 0.05, (n_frames, 31, 4)), axis=0) + [1, 0, 0, 0]
    quats[:, [16, 22, 23, 29, 30]] = [1, 0, 0, 0]
    quats /= np.linalg.norm(quats, axis=-1, keepdims=True)
    root = np.cumsum(rng.normal(0, 1, (n_frames, 4)), axis=0) + [0, 17, 0, 0]
    contacts = (rng.random((n_frames, 4)) < 0.5).astype(float)
    return np.concatenate([quats.reshape(n_frames, 124), root, contacts], axis=1)


def synthetic_subset(seed: int = 0) -> tuple[list[str], list[np.ndarray]]:
    """The 56 subset names with synthetic clips of 20..95 frames."""
    lengths = np.random.default_rng(seed).integers(20, 96, len(SUBSET))
    return SUBSET, [synthetic_clip(int(n), seed + i) for i, n in enumerate(lengths)]


# ---------------------------------------------------------------------------------- names


def test_labels_follow_the_reference_order():
    assert D.STYLES == ("angry", "childlike", "depressed", "neutral", "old", "proud", "sexy",
                        "strutting")
    assert D.CONTENTS == ("walk", "run", "jump", "kick", "punch", "trans")
    assert sorted(D.CONTENT_OF_INDEX) == list(range(1, 29))
    sizes = Counter(D.CONTENT_OF_INDEX.values())
    assert sizes == {"walk": 12, "run": 3, "jump": 2, "punch": 4, "kick": 2, "trans": 5}
    assert [D.CONTENT_OF_INDEX[i] for i in (1, 12, 13, 16, 18, 21, 22, 23, 24)] == [
        "walk", "walk", "run", "jump", "punch", "punch", "kick", "kick", "trans"]
    assert D.style_index("strutting") == 7 and D.content_index("kick") == 3


def test_parse_clip_name():
    clip = D.parse_clip_name(Path("some/folder/proud_22_001.bvh"))
    assert clip == D.ClipName("proud", 22, "kick", 1)
    assert (clip.style_label, clip.content_label) == (5, 3)


@pytest.mark.parametrize(
    "name, complaint",
    [
        ("angry_13.bvh", "style_contentIndex_take"),
        ("angry_13_000_x.bvh", "style_contentIndex_take"),
        ("angry_13_000.txt", "style_contentIndex_take"),
        ("angry_ab_000.bvh", "style_contentIndex_take"),
        ("rest.bvh", "style_contentIndex_take"),
        ("happy_13_000.bvh", "angry, childlike, depressed, neutral, old, proud, sexy, strutting"),
        ("angry_29_000.bvh", "1 walk_s1"),
        ("angry_0_000.bvh", "28 trans_run2jump"),
    ],
)
def test_bad_clip_names_name_the_file_and_the_valid_values(name, complaint):
    with pytest.raises(DataError) as error:
        D.parse_clip_name(f"dir/{name}")
    assert name in str(error.value) and complaint in str(error.value)


def test_label_helpers_list_the_valid_names():
    with pytest.raises(DataError, match="expected one of angry, childlike"):
        D.style_index("happy")
    with pytest.raises(DataError, match="expected one of walk, run, jump, kick, punch, trans"):
        D.content_index("swim")


# -------------------------------------------------------------------------------- windows


def loop_windows(clip: np.ndarray) -> np.ndarray:
    """The reference's loop, written out: start at -8, slice, pad, step 8, stop at N - j < 24."""
    windows, j = [], -8
    while True:
        piece = clip[max(j, 0) : j + 32]
        missing = 32 - len(piece)
        windows.append(np.pad(piece, ((math.ceil(missing / 2), missing // 2), (0, 0)), "symmetric"))
        j += 8
        if len(clip) - j < 24:
            return np.stack(windows)


@pytest.mark.parametrize("n_frames", [1, 2, 5, 15, 16, 23, 24, 25, 31, 32, 33, 39, 40, 41, 95, 200])
def test_make_windows_matches_the_reference_loop_and_count(n_frames):
    clip = np.random.default_rng(n_frames).normal(size=(n_frames, 3))
    windows = D.make_windows(clip)
    assert np.array_equal(windows, loop_windows(clip))
    assert len(windows) == 1 + max(0, (n_frames - 16) // 8) == D.count_windows(n_frames)


def test_window_padding_matches_numpy_symmetric_for_every_short_length():
    for length in range(1, 32):
        clip = np.arange(length, dtype=float)[:, None] * [1.0, -2.0]
        missing = 32 - length
        expected = np.pad(clip, ((math.ceil(missing / 2), missing // 2), (0, 0)), "symmetric")
        # the window holding the whole clip: the first for L <= 24, else the second ([0, L))
        window = D.make_windows(clip)[0 if length <= 24 else 1]
        assert np.array_equal(window, expected), length


def test_first_window_is_mirrored_although_frames_follow():
    clip = np.arange(100.0)[:, None]
    first = D.make_windows(clip)[0, :, 0]
    assert first.tolist() == [3, 2, 1, 0, *range(24), 23, 22, 21, 20]


def test_pad_clip_matches_numpy_and_the_length_rule():
    for n_frames in range(1, 60):
        clip = np.random.default_rng(n_frames).normal(size=(n_frames, 2))
        total = max(4 * (n_frames // 4) + 4, 12)
        missing = total - n_frames
        expected = np.pad(clip, ((math.ceil(missing / 2), missing // 2), (0, 0)), "symmetric")
        assert np.array_equal(D.pad_clip(clip), expected), n_frames
        assert total % 4 == 0 and (1 <= missing <= 4 or n_frames < 12)


def test_make_windows_rejects_an_empty_clip():
    with pytest.raises(DataError, match=r"shape \(0, 132\)"):
        D.make_windows(np.zeros((0, 132)))


# --------------------------------------------------------------------------------- splits


def read_info(path: Path) -> dict:
    """The three-level YAML of xia_full.info (subset -> distribution -> style -> content: n)."""
    info: dict = {}
    subset = style = None
    for line in path.read_text().splitlines():
        depth = (len(line) - len(line.lstrip())) // 2
        key, _, value = line.strip().partition(":")
        if line.startswith("- "):
            info["test_files"].append(line[2:].strip())
        elif key == "test_files":
            info["test_files"] = []
        elif depth == 0:
            subset = key
            info[subset] = {"distribution": {}}
        elif depth == 1 and key == "num_clips":
            info[subset]["num_clips"] = int(value)
        elif depth == 2:
            style = key
            info[subset]["distribution"][style] = {}
        elif depth == 3:
            info[subset]["distribution"][style][key] = int(value)
    return info


def full_release_listing(info: dict) -> list[str]:
    """572 plausible names: the info's test files plus trainfull clips sorting after them."""
    first_index = {"walk": 1, "run": 13, "jump": 16, "punch": 18, "kick": 22, "trans": 24}
    indices = {c: [i for i, k in D.CONTENT_OF_INDEX.items() if k == c] for c in first_index}
    names = list(info["test_files"])
    for style, row in info["trainfull"]["distribution"].items():
        for content, count in row.items():
            taken = {n for n in names if n.startswith(f"{style}_")}
            for k in range(count):  # spread over the class's indices, takes from 010 on
                index = indices[content][k % len(indices[content])]
                name = f"{style}_{index:02d}_{10 + k:03d}.bvh"
                assert name not in taken
                names.append(name)
    return names + ["rest.bvh"]


def distribution(names: list[str]) -> dict:
    counts = Counter((D.parse_clip_name(n).style, D.parse_clip_name(n).content) for n in names)
    return {s: {c: counts[(s, c)] for c in D.CONTENTS} for s in D.STYLES}


def test_reference_split_reproduces_the_full_release_info(reference_dir):
    info = read_info(reference_dir / "xia_full.info")
    names = full_release_listing(info)
    random.Random(0).shuffle(names)
    test, train = D.reference_split(names)
    assert len(test) == info["test"]["num_clips"] == 56
    assert len(train) == info["trainfull"]["num_clips"] == 516
    assert test == info["test_files"]
    assert distribution(test) == info["test"]["distribution"]
    assert distribution(train) == info["trainfull"]["distribution"]
    # train windows (1452 in the info) depend on the unknown clip lengths: not checkable here
    assert D.holdout_split(names) == (test, train)
    assert D.choose_split_rule(names) == "reference"


def test_rotation_split_of_the_public_subset():
    assert D.reference_split(SUBSET) == (SUBSET, [])
    assert D.choose_split_rule(SUBSET) == "rotation"
    heldout, train = D.holdout_split(list(reversed(SUBSET)))
    assert sorted(heldout + train) == SUBSET and not set(heldout) & set(train)
    assert (len(heldout), len(train)) == (16, 40)
    clips = [D.parse_clip_name(n) for n in heldout]
    walks = [c for c in clips if c.content == "walk"]
    assert sorted(c.style for c in walks) == sorted(D.STYLES) and {c.take for c in walks} == {2}
    others = {(c.content, c.style) for c in clips if c.content != "walk"}
    assert others == {("run", "angry"), ("run", "old"), ("jump", "childlike"), ("jump", "proud"),
                      ("kick", "depressed"), ("kick", "sexy"), ("punch", "neutral"),
                      ("punch", "strutting")}
    present = {c.content for c in map(D.parse_clip_name, SUBSET)}
    trained = {c.content for c in map(D.parse_clip_name, train)}
    assert {c.content for c in clips} == present == trained


def test_holdout_split_rejects_unknown_rules():
    with pytest.raises(DataError, match="auto, reference, rotation"):
        D.holdout_split(SUBSET, "random")


# ------------------------------------------------------------------------------ normaliser


@pytest.fixture(scope="module")
def windows() -> np.ndarray:
    clips = [synthetic_clip(n, seed) for seed, n in enumerate([40, 57, 90])]
    return np.concatenate([D.make_windows(c) for c in clips])


def test_normalizer_statistics(windows):
    norm = D.Normalizer.fit(windows, std_floor=D.REFERENCE_STD_FLOOR)
    frames = windows[..., :128].reshape(-1, 128)
    assert np.allclose(norm.mean, frames.mean(0)) and norm.mean.shape == (128,)
    moving = frames.std(0) > 0
    assert np.allclose(norm.std[moving], frames.std(0, ddof=0)[moving])
    assert np.all(norm.std[~moving] == 1e-9)
    constant = np.zeros(128, bool)
    for joint in (16, 22, 23, 29, 30):
        constant[4 * joint : 4 * joint + 4] = True
    assert np.array_equal(norm.constant, constant)
    assert norm.active.tolist() == [c for c in range(124) if not constant[c]]
    assert len(norm.active) == 104


def test_std_floor_bounds_small_stds(windows):
    still = windows.copy()
    still[..., 8] = 0.5 + 1e-6 * np.arange(still[..., 8].size).reshape(still.shape[:2])
    reference = D.Normalizer.fit(still, D.REFERENCE_STD_FLOOR)
    floored = D.Normalizer.fit(still)
    assert reference.std[8] < 1e-3 and floored.std[8] == D.DEFAULT_STD_FLOOR
    assert np.all(floored.std >= D.DEFAULT_STD_FLOOR) and not floored.constant[8]


def test_normalize_denormalize_round_trip_numpy_and_torch(windows):
    norm = D.Normalizer.fit(windows)
    x = windows[..., :128].transpose(0, 2, 1)  # [K, 128, T]
    z = norm.normalize(x)
    assert np.allclose(norm.denormalize(z), x)
    zt = norm.normalize(torch.from_numpy(x).float())
    assert zt.dtype == torch.float32 and torch.allclose(zt, torch.from_numpy(z).float(), atol=1e-5)
    back = norm.denormalize(zt * 1.1)  # off-manifold z: quaternions must come back unit
    quats = back[:, :124].reshape(len(x), 31, 4, -1)
    assert torch.allclose(quats.norm(dim=2), torch.ones(()), atol=1e-6)


def test_split_and_merge_restore_raw_features(windows):
    norm = D.Normalizer.fit(windows)
    z = norm.normalize(windows[..., :128].transpose(0, 2, 1))
    rot, root = norm.split(z)
    assert rot.shape == (len(z), 104, 32) and root.shape == (len(z), 4, 32)
    contacts = windows[..., 128:].transpose(0, 2, 1)
    merged = norm.merge(rot, root, contacts)
    assert merged.shape == windows.shape and np.allclose(merged, windows)
    logits = np.where(contacts > 0, 3.0, -3.0)
    assert np.array_equal(norm.merge(rot, root, logits)[..., 128:], windows[..., 128:])
    assert np.array_equal(norm.merge(rot, root, contacts * 0.8, 0.5)[..., 128:], windows[..., 128:])
    assert np.all(norm.merge(rot, root)[..., 128:] == 0)


def test_merge_keeps_autograd(windows):
    norm = D.Normalizer.fit(windows)
    z = torch.from_numpy(norm.normalize(windows[:2, :, :128].transpose(0, 2, 1))).float()
    rot, root = norm.split(z)
    rot = rot.clone().requires_grad_()
    merged = norm.merge(rot, root, torch.zeros(2, 4, 32))
    assert merged.shape == (2, 32, 132) and merged.dtype == torch.float32
    merged[..., :128].square().sum().backward()
    assert rot.grad is not None and rot.grad.abs().sum() > 0


def test_normalizer_dict_round_trip(windows):
    norm = D.Normalizer.fit(windows, std_floor=0.05)
    again = D.Normalizer.from_dict(norm.to_dict())
    assert again.std_floor == 0.05 and np.array_equal(again.active, norm.active)
    for key, value in norm.to_dict().items():
        assert np.array_equal(again.to_dict()[key], value)


def test_root_velocity_integrates_back_to_the_root(windows):
    """Steps of a true root, integrated and placed by that root, give the root again (yaw wrap too)."""
    wrapped = windows.copy()
    wrapped[..., 127] = D._wrap_angle(wrapped[:, :1, 127] + np.linspace(0, 9, wrapped.shape[1]))  # crosses +-pi
    norm = D.Normalizer.fit(wrapped)
    root = torch.from_numpy(norm.normalize(wrapped[..., :128].transpose(0, 2, 1)))[:, 124:]
    steps = norm.root_velocity(root)
    assert steps.shape == (len(root), 4, root.shape[-1] - 1)
    raw_steps = np.diff(wrapped[..., 124:128], axis=1)
    assert np.abs(raw_steps[..., 3]).max() > np.pi  # the raw yaw jumps at the wrap ...
    assert (steps[:, 3].abs() * norm.root_velocity_std[3]).max() < 0.5  # ... its steps do not
    assert torch.allclose(norm.integrate_root(root, steps), root, atol=1e-9)


def test_integrate_root_is_smooth_where_the_root_head_is_not():
    """Per-frame noise on the placed root does not reach the trajectory: only its mean does."""
    rng = np.random.default_rng(0)
    norm = D.Normalizer(np.zeros(128), np.ones(128), np.zeros(128, bool), root_velocity_std=np.ones(4))
    steps = torch.full((1, 4, 9), 0.1, dtype=torch.float64)
    noisy = torch.from_numpy(rng.normal(size=(1, 4, 10)))
    path = norm.integrate_root(noisy, steps)
    assert torch.allclose(path.diff(dim=-1)[:, :3], steps[:, :3])
    assert torch.allclose(path[:, :3].mean(-1), noisy[:, :3].mean(-1))
    with pytest.raises(DataError, match="root_velocity_std"):
        D.Normalizer(np.zeros(128), np.ones(128), np.zeros(128, bool)).root_velocity(noisy)


# ---------------------------------------------------------------------- dataset and loader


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
        expected = sum(D.count_windows(n) for n in lengths[prepared.clip_heldout == held])
        assert counts[split]["windows"] == expected
        assert sum(counts[split][c] for c in D.CONTENTS) == expected
    assert not set(prepared.train.clips) & set(prepared.heldout.clips)
    names = prepared.clip_names
    assert all(D.parse_clip_name(names[c] + ".bvh").style_label == s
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


def test_loader_reshuffles_every_epoch_reproducibly(prepared):
    def epochs(seed: int) -> list[list[float]]:
        """The first value of every item, in the order served, for two epochs."""
        loader = D.make_loader(prepared.dataset(), batch_size=16, seed=seed)
        batches = D.forever(loader)
        order = [next(batches)["x"][:, 0, 0].tolist() for _ in range(2 * len(loader))]
        return [sum(order[: len(loader)], []), sum(order[len(loader) :], [])]

    first, second = epochs(7)
    assert first != second  # a new order each epoch (reference bug B12)
    assert epochs(7) == [first, second] and epochs(8) != [first, second]
    loader = D.make_loader(prepared.dataset(), batch_size=16, seed=0)
    assert len(loader) == len(prepared.train) // 16
    with pytest.raises(DataError, match="larger than the dataset"):
        D.make_loader(prepared.dataset("heldout"), batch_size=1000, seed=0)


def test_prepared_save_load_round_trip(prepared, tmp_path):
    path = prepared.save(tmp_path / "xia.npz")
    again = D.PreparedData.load(path)
    assert again.clip_names == prepared.clip_names and again.split_rule == "rotation"
    assert all(np.array_equal(a, b) for a, b in zip(again.clips, prepared.clips))
    for split in ("train", "heldout"):
        for key, value in vars(getattr(prepared, split)).items():
            assert np.array_equal(getattr(getattr(again, split), key), value)
    assert np.array_equal(again.normalizer.std, prepared.normalizer.std)
    assert again.data_hash == "synthetic" and not list(tmp_path.glob(".*.tmp"))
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
        assert "get_xia.py" in message and "SMLIB_DATA" in message and "mocap_xia.zip" in message


def test_a_misnamed_file_in_a_folder_is_named(tmp_path):
    (tmp_path / "angry_01_000.bvh").write_text("x")
    (tmp_path / "angry-walk.bvh").write_text("x")
    with pytest.raises(DataError, match="angry-walk.bvh"):
        D.load_dataset(tmp_path, cache_dir=tmp_path / "cache")


def test_ensure_xia_with_a_missing_smlib_data(monkeypatch, tmp_path):
    monkeypatch.setenv("SMLIB_DATA", str(tmp_path / "nowhere"))
    with pytest.raises(DataError, match=re.escape(f"SMLIB_DATA={tmp_path / 'nowhere'}")):
        D.ensure_xia()
    monkeypatch.setenv("SMLIB_DATA", str(tmp_path))
    with pytest.raises(DataError, match="no .bvh files"):
        D.ensure_xia()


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
        assert counts[split]["windows"] == sum(map(D.count_windows, lengths))
        assert all(counts[split][c] > 0 for c in ("walk", "run", "jump", "kick", "punch"))
    assert (counts["train"]["windows"], counts["heldout"]["windows"]) == (191, 84)
    constant = xia.normalizer.constant
    assert constant[:124].sum() == 20 and not constant[124:].any()
    assert (np.flatnonzero(constant)[::4] // 4).tolist() == [16, 22, 23, 29, 30]
    assert len(xia.normalizer.active) == 104


def test_windows_have_continuous_quaternion_signs(xia):
    """Same rotations as the reference windows, no hemisphere jumps, and mean w >= 0 per track."""
    as_is = np.concatenate([D.make_windows(xia.clips[i]) for i in np.flatnonzero(~xia.clip_heldout)])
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
    assert np.array_equal(data.heldout.windows, np.concatenate([D.make_windows(data.clips[i]) for i in held]))
    assert D.PreparedData.load(next(tmp_path.glob("*-as_is-*.npz"))).quaternion_signs == "as_is"
    with pytest.raises(DataError, match="quaternion_signs"):
        D.load_dataset(bvh_dir, quaternion_signs="canonical", cache_dir=tmp_path)


def test_continuous_signs_on_a_synthetic_flip():
    clip = synthetic_clip(40, 0)
    windows = D.make_windows(clip)
    flipped = windows.copy()
    flipped[:, 5:17, 4:8] *= -1  # joint 1 jumps to the other hemisphere and back
    flipped[:, :, 8:12] *= -1  # joint 2 is on the negative hemisphere throughout
    fixed = D.continuous_quaternion_signs(flipped)
    expected = D.continuous_quaternion_signs(windows)
    assert np.allclose(fixed, expected)


def test_cli_prepare_prints_the_counts(small_folder, tmp_path, capsys):
    out = tmp_path / "out.npz"
    assert cli(["prepare", "--data", str(small_folder), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert re.search(r"train\s+\d+\s+\d+", printed) and re.search(r"heldout\s+\d+\s+\d+", printed)
    assert D.PreparedData.load(out).counts()["heldout"]["clips"] == 4  # 2 walks, 1 run, 1 jump
