"""smlib.runs: loading a run, the data check, slim checkpoints, the pretrained model."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from smlib import recipe, runs, train as T
from smlib.data import PreparedData
from smlib.diffusion import SampleResult
from smlib.errors import CheckpointError, SmlibError
from tiny import states_equal, subset, tiny_config


@pytest.fixture(scope="module")
def small(xia: PreparedData) -> PreparedData:
    return subset(xia, 16)


def test_load_run_round_trip_and_data_check(xia, small, tmp_path):
    T.train(tiny_config(max_steps=3), small, tmp_path, progress=False)
    run = runs.load_run(tmp_path / "checkpoint.pt")
    state = runs.load_checkpoint(tmp_path)
    assert run.step == 3 and not run.model.training
    assert states_equal(run.model.state_dict(), state["ema"])  # sampling uses the EMA weights
    assert run.diffusion.num_timesteps == 1000 and run.history["step"].tolist() == [1, 2, 3]
    np.testing.assert_array_equal(run.normalizer.mean, small.normalizer.mean)
    out = run.model(torch.zeros(2, 104, 32), torch.tensor([0, 999]), torch.tensor([0, 8]),
                    torch.tensor([1, 6]))
    assert set(out) == {"eps", "root", "contacts", "root_velocity"}
    per_frame = {"root": out["root"], "contacts": out["contacts"]}
    assert run.decode(SampleResult(out["eps"], per_frame, [])).shape == (2, 32, 132)
    smooth = run.decode(SampleResult(out["eps"], out, []))
    assert smooth.shape == (2, 32, 132) and np.isfinite(smooth).all()
    with pytest.raises(SmlibError, match="root head"):
        run.decode(SampleResult(out["eps"], {}, []))
    runs.check_data(run, small)
    with pytest.raises(CheckpointError, match="hash"):
        runs.check_data(run, dataclasses.replace(small, data_hash="0" * 64))

    slim = runs.export_for_sampling(tmp_path, tmp_path / "pretrained")
    assert slim.stat().st_size < 0.5 * (tmp_path / "checkpoint.pt").stat().st_size
    light = runs.load_run(slim.parent)
    assert states_equal(light.model.state_dict(), run.model.state_dict()) and light.step == 3
    assert light.history["step"].tolist() == [1, 2, 3]
    with pytest.raises(CheckpointError, match="slim checkpoint"):
        T.train(dataclasses.replace(light.config, max_steps=6), small, slim.parent, resume=True,
                progress=False)


def test_the_pretrained_cpu_model_is_the_cpu_preset(monkeypatch):
    """smlib/pretrained/cpu was made by `smlib train --preset cpu`: its config is the preset's (the
    device it ran on aside), its checkpoint loads, and its normaliser has the root-velocity unit its
    head needs."""
    monkeypatch.delenv("SMLIB_FAST", raising=False)
    folder = runs.pretrained_dir()
    saved = json.loads((folder / "config.json").read_text())
    assert recipe.config_differences(saved, recipe.TrainConfig.preset("cpu").to_dict(), ignore=("device",)) == []
    assert saved["device"] in ("auto", "cpu")
    run = runs.load_run(folder / "checkpoint.pt")
    assert run.step == saved["max_steps"] and run.normalizer.root_velocity_std is not None
    assert run.config.to_dict() == saved

