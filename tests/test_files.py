"""Atomic writes (smlib.files): the target holds the old file or the new one, never a part."""

import json
import math

import pytest

from smlib.files import atomic_destination, atomic_write, atomic_write_json, atomic_write_text


def test_atomic_write_creates_folders_and_leaves_no_temporary(tmp_path):
    path = atomic_write_text(tmp_path / "a" / "b" / "note.txt", "hello")
    assert path.read_text() == "hello" and [p.name for p in path.parent.iterdir()] == ["note.txt"]


def test_a_failing_writer_keeps_the_old_file(tmp_path):
    path = atomic_write_text(tmp_path / "model.bin", "old")

    def half_write(handle):
        handle.write(b"new but")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(path, half_write)
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["model.bin"]


def test_atomic_destination_keeps_the_suffix_and_moves_on_success_only(tmp_path):
    with atomic_destination(tmp_path / "clip.gif") as tmp:
        assert tmp.suffix == ".gif" and tmp.parent == tmp_path
        tmp.write_bytes(b"GIF89a")
    assert (tmp_path / "clip.gif").read_bytes() == b"GIF89a"
    with pytest.raises(ValueError), atomic_destination(tmp_path / "clip.gif") as tmp:
        tmp.write_bytes(b"broken")
        raise ValueError("writer failed")
    assert (tmp_path / "clip.gif").read_bytes() == b"GIF89a" and len(list(tmp_path.iterdir())) == 1


def test_json_is_strict(tmp_path):
    path = atomic_write_json(tmp_path / "m.json", {"fid": 2.5})
    assert json.loads(path.read_text()) == {"fid": 2.5}
    with pytest.raises(ValueError):
        atomic_write_json(tmp_path / "m.json", {"fid": math.nan})
    assert json.loads(path.read_text()) == {"fid": 2.5}


def test_to_storable_round_trips_numpy_through_a_weights_only_load(tmp_path):
    import numpy as np
    import torch

    from smlib.files import to_numpy, to_storable

    values = {"mean": np.arange(4.0), "count": np.int64(7), "nested": {"std": np.ones((2, 2), np.float32)}, "name": "xia"}
    path = atomic_write(tmp_path / "state.pt", lambda handle: torch.save(to_storable(values), handle))
    back = to_numpy(torch.load(path, weights_only=True))
    assert back["count"] == 7 and back["name"] == "xia"
    assert np.array_equal(back["mean"], values["mean"]) and back["nested"]["std"].dtype == np.float32
