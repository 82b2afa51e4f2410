"""smlib.recipe: the presets, the config round trip, the variants of Tables 2-3."""

from __future__ import annotations

import dataclasses
import json

import pytest

from smlib import losses, recipe
from smlib import train as T
from smlib.errors import SmlibError
from tiny import TINY


def test_presets_and_config_round_trip():
    for name in recipe.PRESETS:
        cfg = recipe.TrainConfig.preset(name)
        assert cfg.lr == 2e-4 and cfg.betas == (0.9, 0.999) and cfg.eps == 1e-8  # Table 1
        assert cfg.disc_lr == 1e-4 and cfg.ema_decay == 0.9999 and cfg.num_timesteps == 1000
        values = json.loads(json.dumps(cfg.to_dict()))
        assert recipe.TrainConfig.from_dict(values) == cfg
    assert recipe.TrainConfig.preset("gpu").batch_size == 128
    gpu_losses, cpu_losses = recipe.TrainConfig.preset("gpu").losses, recipe.TrainConfig.preset("cpu").losses
    assert gpu_losses == losses.LossWeights()  # the paper's Eq. 12 weights and Eqs. 9-10 as printed
    assert (cpu_losses.physical_target, cpu_losses.velocity, cpu_losses.acceleration) == ("data", 30.0, 30.0)
    with pytest.raises(SmlibError, match="valid presets: cpu, gpu"):
        recipe.TrainConfig.preset("laptop")
    with pytest.raises(SmlibError, match="unknown TrainConfig keys"):
        recipe.TrainConfig.from_dict({"learning_rate": 1.0})
    with pytest.raises(SmlibError, match="timestep_sampling"):
        dataclasses.replace(recipe.TrainConfig(), timestep_sampling="stratified").validate()


@pytest.mark.parametrize("name", ["cpu", "gpu"])
def test_presets_ignore_fast_mode_and_apply_fast_mode_shrinks_them(monkeypatch, name):
    monkeypatch.delenv("SMLIB_FAST", raising=False)
    plain = recipe.TrainConfig.preset(name)
    assert recipe.apply_fast_mode(plain) is plain
    monkeypatch.setenv("SMLIB_FAST", "1")
    assert recipe.TrainConfig.preset(name) == plain and plain.max_steps == {"cpu": 7_500, "gpu": 200_000}[name]
    fast = recipe.apply_fast_mode(plain)
    assert (fast.max_steps, fast.checkpoint_every) == (recipe.FAST_MAX_STEPS, recipe.FAST_CHECKPOINT_EVERY) == (20, 10)
    assert dataclasses.replace(fast, max_steps=plain.max_steps, checkpoint_every=plain.checkpoint_every) == plain


def test_switches_and_baselines_choose_the_terms():
    cfg = recipe.TrainConfig(model=TINY)
    assert T.active_terms(cfg) == ["noise", "root", "foot", "velocity", "acceleration", "adversarial"]
    off = recipe.apply_switches(cfg, no_foot=True, no_root=True, no_physical=True, no_disc=True)
    assert T.active_terms(off) == ["noise"]
    ddpm = recipe.apply_switches(cfg, baseline="ddpm")
    assert T.active_terms(ddpm) == ["noise"] and not ddpm.model.multitask
    findlay = recipe.apply_switches(cfg, baseline="findlay")
    assert T.active_terms(findlay) == ["noise", "adversarial"]
    assert not findlay.model.multitask and findlay.model.attention_levels == ()
    with pytest.raises(SmlibError, match="valid baselines: ddpm, findlay"):
        recipe.apply_switches(cfg, baseline="mdm")



def test_augmentation_levers_default_off_and_old_configs_still_resume():
    assert (T.TrainConfig().random_crops, T.TrainConfig().mirror, T.TrainConfig().r1_gamma) == (False, False, 0.0)
    cpu = T.TrainConfig.preset("cpu")
    assert (cpu.random_crops, cpu.mirror, cpu.r1_gamma) == (True, False, 10.0)  # decision D18
    cfg = T.TrainConfig.preset("gpu")
    saved = cfg.to_dict()
    for key in ("random_crops", "mirror", "r1_gamma"):
        del saved[key]  # a config written before the levers existed
    assert T.TrainConfig.from_dict(saved) == cfg
    assert T.config_differences(saved, cfg.to_dict()) == []
    changed = dataclasses.replace(cfg, mirror=True).to_dict()
    assert T.config_differences(saved, changed) == ["mirror: checkpoint False vs now True"]
    with pytest.raises(SmlibError, match="r1_gamma=-1.0"):
        dataclasses.replace(cfg, r1_gamma=-1.0).validate()
