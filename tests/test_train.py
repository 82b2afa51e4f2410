"""The trainer: overfitting, bit-exact resume, atomic checkpoints, the NaN guard, ablation
switches, load_run, bad input, the CLI and 2-rank DDP. Tiny models on the real 56-file data."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from smlib import cli, losses, recipe, runs
from smlib import train as T
from smlib.data import PreparedData
from smlib.windows import WindowSet
from smlib.diffusion import SampleResult
from smlib.errors import CheckpointError, DataError, SmlibError, TrainingError
from smlib.models import Denoiser, ModelConfig
from tiny import TINY, states_equal, subset, tiny_config

@pytest.fixture(scope="module")
def small(xia: PreparedData) -> PreparedData:
    return subset(xia, 16)


@pytest.fixture(scope="module")
def npz(xia: PreparedData, tmp_path_factory) -> Path:
    return subset(xia, 32).save(tmp_path_factory.mktemp("npz") / "small.npz")


def test_epoch_batches_reshuffle_and_shard():
    batches = T.EpochBatches(10, 3, seed=1)
    epoch0 = torch.cat([batches(s) for s in range(3)])
    epoch1 = torch.cat([batches(s) for s in range(3, 6)])
    assert len(set(epoch0.tolist())) == 9 and not torch.equal(epoch0, epoch1)  # B12 fixed
    assert torch.equal(T.EpochBatches(10, 3, seed=1)(4), batches(4))  # a pure function of the step
    ranks = [T.EpochBatches(10, 2, seed=1, rank=r, world=2) for r in range(2)]
    shards = [set(torch.cat([b(s) for s in range(2)]).tolist()) for b in ranks]
    assert not shards[0] & shards[1] and len(shards[0]) == len(shards[1]) == 4
    with pytest.raises(DataError, match="fewer than one batch"):
        T.EpochBatches(5, 3, seed=0, world=2)


def test_ema_warm_up_follows_the_reference_formula():
    model = torch.nn.Linear(1, 1, bias=False)
    torch.nn.init.zeros_(model.weight)
    ema = T.EMA(model, decay=0.9999)
    expected = 0.0
    for n in range(3):
        with torch.no_grad():
            model.weight.fill_(float(n + 1))
        ema.update(model, n)
        decay = min(0.9999, (1 + n) / (10 + n))  # 0.1, 2/11, 0.25
        expected = decay * expected + (1 - decay) * (n + 1)
        assert ema.model.weight.item() == pytest.approx(expected, rel=1e-6)
    assert not ema.model.training and not ema.model.weight.requires_grad


def test_losses_finite_and_decreasing_on_a_fixed_batch(small, tmp_path):
    data = subset(small, 8)  # one batch: every step sees the same 8 windows
    cfg = tiny_config(max_steps=30, checkpoint_every=30, lr=3e-3)
    history = T.train(cfg, data, tmp_path, progress=False)
    assert history["step"] == list(range(1, 31))
    for name in T.active_terms(cfg) + ["total", "disc"]:
        assert np.isfinite(history[name]).all(), name
    # measured (first 5 vs last 5 steps): noise 0.85 -> 0.33, foot 0.69 -> 0.61, total 3.0 -> 1.7
    for name, factor in [("noise", 0.7), ("root", 0.8), ("foot", 0.95), ("velocity", 0.5),
                         ("acceleration", 0.5), ("total", 0.8)]:
        first, last = np.mean(history[name][:5]), np.mean(history[name][-5:])
        assert last < factor * first, (name, first, last)
    assert (tmp_path / "config.json").exists() and (tmp_path / "history.csv").exists()


def test_resume_equals_uninterrupted_run_bit_for_bit(small, tmp_path):
    """With dropout on (it draws from torch's global RNG) and the caller's RNG elsewhere when it
    resumes: checkpoints hold no RNG state, every draw of a step is seeded from (seed, rank, step)."""
    cfg = tiny_config(max_steps=6, checkpoint_every=3, timestep_sampling="antithetic",
                      model=dataclasses.replace(TINY, dropout=0.3))
    T.train(cfg, small, tmp_path / "straight", progress=False)
    T.train(dataclasses.replace(cfg, max_steps=3), small, tmp_path / "resumed", progress=False)
    torch.manual_seed(12345)
    torch.rand(1000)  # a caller that drew something else in between
    T.train(cfg, small, tmp_path / "resumed", resume=True, progress=False)
    a = runs.load_checkpoint(tmp_path / "straight")
    b = runs.load_checkpoint(tmp_path / "resumed")
    assert a["step"] == b["step"] == 6
    for key in ("model", "ema", "disc", "opt", "disc_opt"):
        assert states_equal(a[key], b[key]), key
    rows = runs.read_history(tmp_path / "resumed")
    assert rows["step"].tolist() == list(range(1, 7))  # resumed history continues, no duplicates


def test_a_run_depends_on_its_seed_only(small, tmp_path):
    cfg = tiny_config(max_steps=2)
    torch.manual_seed(123)
    before = torch.get_rng_state()
    T.train(cfg, small, tmp_path / "a", progress=False)
    assert torch.equal(torch.get_rng_state(), before)  # the caller's RNG is left alone
    torch.manual_seed(999)
    T.train(cfg, small, tmp_path / "b", progress=False)
    T.train(dataclasses.replace(cfg, seed=4), small, tmp_path / "c", progress=False)
    a, b, c = (runs.load_checkpoint(tmp_path / name)["model"] for name in "abc")
    assert states_equal(a, b) and not states_equal(a, c)


def test_crash_while_saving_keeps_the_previous_checkpoint(small, tmp_path, monkeypatch):
    cfg = tiny_config(max_steps=3, checkpoint_every=3)
    T.train(cfg, small, tmp_path, progress=False)
    before = (tmp_path / "checkpoint.pt").read_bytes()

    def dying_save(obj, f, *args, **kwargs):
        f.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", dying_save)
    with pytest.raises(OSError, match="disk full"):
        T.train(dataclasses.replace(cfg, max_steps=6), small, tmp_path, resume=True, progress=False)
    monkeypatch.undo()
    assert (tmp_path / "checkpoint.pt").read_bytes() == before
    assert runs.load_checkpoint(tmp_path)["step"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt", "config.json", "history.csv"]


def test_non_finite_loss_stops_with_step_and_term(small, tmp_path, monkeypatch):
    calls = {"n": 0}
    real_foot = losses.foot_contact_loss

    def foot_goes_nan(*args, **kwargs):
        calls["n"] += 1
        value = real_foot(*args, **kwargs)
        return value * float("nan") if calls["n"] == 5 else value

    monkeypatch.setattr(losses, "foot_contact_loss", foot_goes_nan)
    with pytest.raises(TrainingError, match=r"step 5: non-finite loss term\(s\) foot=nan.*step 3"):
        T.train(tiny_config(max_steps=8, checkpoint_every=3), small, tmp_path, progress=False)
    assert runs.load_checkpoint(tmp_path)["step"] == 3
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]


def test_alpha_bar_weighting_tames_the_physical_terms(small, tmp_path):
    first = {w: T.train(tiny_config(max_steps=1, physical_weighting=w), small, tmp_path / w,
                        progress=False) for w in recipe.PHYSICAL_WEIGHTINGS}
    for term in ("velocity", "acceleration"):  # eps errors amplified by 1/sqrt(alpha_bar_t)
        assert first["none"][term][0] > 20 * first["alpha_bar"][term][0], term
    assert first["none"]["noise"] == first["alpha_bar"]["noise"]  # the same draws


def test_physical_target_data_matches_the_clip_instead_of_zero(small, tmp_path):
    # An untrained x0 model predicts exactly 0 (zero-initialised head and filter): a still clip.
    model = dataclasses.replace(TINY, prediction="x0")
    first = {target: T.train(tiny_config(model=model, max_steps=1,
                                         losses=losses.LossWeights(physical_target=target)),
                             small, tmp_path / target, progress=False) for target in ("zero", "data")}
    for term in ("velocity", "acceleration"):
        assert first["zero"][term][0] == 0.0, term  # Eqs. 9-10: a still estimate costs nothing
        assert first["data"][term][0] > 1e-3, term  # ... but it misses the clip's own motion
    assert first["zero"]["noise"] == first["data"]["noise"]


def test_switched_off_terms_are_absent_and_carry_no_gradient(small, tmp_path):
    cfg = recipe.apply_switches(tiny_config(max_steps=3), no_root=True, no_physical=True, no_disc=True)
    history = T.train(cfg, small, tmp_path, progress=False)
    assert not {"root", "velocity", "acceleration", "adversarial", "disc"} & set(history)
    assert {"noise", "foot", "total"} <= set(history)
    state = runs.load_checkpoint(tmp_path)
    assert state["disc"] is None and state["disc_opt"] is None
    torch.manual_seed(cfg.seed)
    initial = Denoiser(dataclasses.replace(cfg.model, n_channels=104)).state_dict()
    root_head = [k for k in initial if k.startswith("root_head")]
    assert root_head and all(torch.equal(state["model"][k], initial[k]) for k in root_head)
    assert not torch.equal(state["model"]["contact_head.0.weight"], initial["contact_head.0.weight"])


@pytest.mark.parametrize("baseline", recipe.BASELINES)
def test_baselines_train_and_diffuse_the_root(small, tmp_path, baseline):
    cfg = recipe.apply_switches(tiny_config(max_steps=2), baseline=baseline)
    history = T.train(cfg, small, tmp_path, progress=False)
    assert set(T.active_terms(cfg)) <= set(history)
    run = runs.load_run(tmp_path)
    assert run.config.model.n_channels == 104 + 4
    x0 = torch.zeros(2, 108, 32)
    assert run.decode(SampleResult(x0, {}, [])).shape == (2, 32, 132)


def test_bad_checkpoints_and_folders(small, tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint file"):
        runs.load_run(tmp_path / "nothing")
    (tmp_path / "junk.pt").write_bytes(os.urandom(256))
    with pytest.raises(CheckpointError, match="not a readable smlib checkpoint"):
        runs.load_run(tmp_path / "junk.pt")

    cfg = tiny_config(max_steps=3)
    T.train(cfg, small, tmp_path / "run", progress=False)
    saved = (tmp_path / "run" / "checkpoint.pt").read_bytes()
    with pytest.raises(CheckpointError, match="already holds a run"):
        T.train(cfg, small, tmp_path / "run", progress=False)
    with pytest.raises(CheckpointError, match=r"another config.*lr"):
        T.train(dataclasses.replace(cfg, lr=1e-4, max_steps=6), small, tmp_path / "run",
                resume=True, progress=False)
    with pytest.raises(CheckpointError, match="other data"):
        T.train(dataclasses.replace(cfg, max_steps=6), dataclasses.replace(small, data_hash="x"),
                tmp_path / "run", resume=True, progress=False)
    assert (tmp_path / "run" / "checkpoint.pt").read_bytes() == saved  # nothing overwritten

    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(CheckpointError, match="not writable"):
        T.train(cfg, small, blocker / "run", progress=False)
    with pytest.raises(DataError, match="fewer than one batch"):
        T.train(cfg, subset(small, 5), tmp_path / "few", progress=False)
    assert not (tmp_path / "few" / "checkpoint.pt").exists()
    w = small.train
    ninth_style = WindowSet(w.windows, np.full_like(w.styles, 8), w.contents, w.clips)
    with pytest.raises(DataError, match="style label 8 outside 0..7"):
        T.train(cfg, dataclasses.replace(small, train=ninth_style), tmp_path / "odd", progress=False)
    with pytest.raises(SmlibError, match="unknown training preset"):
        recipe.TrainConfig.preset("tiny")


def test_cli_smoke(npz, tmp_path, capsys):
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(tiny_config().to_dict()))
    args = ["train", "--config", str(config), "--data", str(npz), "--out", str(tmp_path / "run"),
            "--seed", "5", "--no-foot", "--quiet"]
    assert cli.main([*args, "--max-steps", "2"]) == 0
    assert "trained to step 2" in capsys.readouterr().out
    run = runs.load_run(tmp_path / "run")
    assert run.step == 2 and run.config.seed == 5 and not run.config.losses.use_foot
    assert "foot" not in run.history
    assert cli.main([*args, "--max-steps", "3", "--resume"]) == 0
    assert runs.load_run(tmp_path / "run").step == 3
    assert cli.main([*args, "--max-steps", "4"]) == 1  # exists, neither --resume nor --overwrite
    assert "already holds a run" in capsys.readouterr().err
    assert cli.main(["train", "--config", str(tmp_path / "missing.json"), "--out", str(tmp_path)]) == 1
    assert "cannot read the config" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["train", "--preset", "laptop", "--out", str(tmp_path)])


@pytest.mark.slow
def test_ddp_two_ranks_end_identical(npz, tmp_path):
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(tiny_config(batch_size=8, max_steps=3, checkpoint_every=3).to_dict()))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(T.__file__).parents[1])}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               "-m", "smlib", "train", "--config", str(config), "--data", str(npz),
               "--out", str(tmp_path / "run"), "--quiet"]
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    state = runs.load_checkpoint(tmp_path / "run")
    assert state["data_position"]["world_size"] == 2 and state["step"] == 3
    digests = state["param_digests"]
    assert len(digests) == 2 and digests[0] == digests[1]
    model = Denoiser(ModelConfig.from_dict(state["config"]["model"]))
    model.load_state_dict(state["model"])
    assert runs.parameter_digest(model) == digests[0]



# ----------------------------------------------------------------------------- the adversarial game


class RecordingDisc(torch.nn.Module):
    """Scores every patch with one learnable constant and records what it was shown."""

    def __init__(self, score: float):
        super().__init__()
        self.score = torch.nn.Parameter(torch.tensor(score))
        self.seen: list[tuple] = []

    def forward(self, x0, root=None, contacts=None, style=None, content=None):
        self.seen.append((x0.detach(), None if contacts is None else contacts.detach()))
        return self.score.expand(len(x0), 8) + 0 * x0.mean(dim=(1, 2))[:, None]


def build_parts(small, **changes):
    cfg = tiny_config(**changes)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, n_channels=len(small.normalizer.active)))
    parts, _ = T._build(cfg, small.normalizer, torch.device("cpu"), 1, None)
    tensors = T._training_tensors(small)
    return parts, {k: v[:8] for k, v in tensors.items()}


def test_the_generator_term_is_the_generators_objective_not_the_discriminators(small):
    """B2: the reference added D's own loss to the generator's; here it is (D(fake) - 1)^2."""
    parts, batch = build_parts(small)
    parts.disc = parts.disc_core = RecordingDisc(0.3)
    terms, disc = T.loss_terms(parts, batch, torch.Generator().manual_seed(0))
    assert terms["adversarial"].item() == pytest.approx((0.3 - 1) ** 2)
    assert disc["loss"].item() == pytest.approx((0.3 - 1) ** 2 + 0.3**2)  # Eq. 11, what D minimises
    assert disc["real"].item() == pytest.approx(0.3) and disc["fake"].item() == pytest.approx(0.3)
    # the generator's term moves the denoiser so that a fixed linear D scores its clips higher
    parts, batch = build_parts(small)
    generator = torch.Generator()
    before = []
    for step in range(2):
        generator.manual_seed(7)
        terms, _ = T.loss_terms(parts, batch, generator)
        before.append(terms["adversarial"].item())
        if step == 0:
            parts.opt.zero_grad()
            terms["adversarial"].backward()
            parts.opt.step()
    assert before[1] < before[0]


def test_the_discriminator_sees_real_and_generated_clips_in_the_same_form(small):
    parts, batch = build_parts(small, clip_x0=2.0)
    parts.disc = parts.disc_core = RecordingDisc(0.5)
    T.loss_terms(parts, batch, torch.Generator().manual_seed(0))
    fake_for_generator, both = parts.disc_core.seen
    real, fake = both[0][:8], both[0][8:]
    assert batch["x"].abs().max() > 2.0  # real windows do exceed the clamp ...
    assert real.abs().max() <= 2.0 and fake.abs().max() <= 2.0  # ... and both sides are clamped alike
    for contacts in (both[1][:8], both[1][8:], fake_for_generator[1]):
        assert set(contacts.unique().tolist()) <= {0.0, 1.0}  # 0/1 on both sides


def test_hard_contacts_are_exact_in_value_and_soft_in_gradient():
    logits = torch.tensor([-2.0, 0.5, 3.0], requires_grad=True)
    hard = T.hard_contacts(logits)
    assert hard.tolist() == [0.0, 1.0, 1.0]
    hard.sum().backward()
    sigmoid = torch.sigmoid(logits.detach())
    torch.testing.assert_close(logits.grad, sigmoid * (1 - sigmoid))


def test_history_logs_the_discriminators_game(small, tmp_path):
    history = T.train(tiny_config(max_steps=4), small, tmp_path, progress=False)
    for key in ("disc", "d_real", "d_fake"):
        assert len(history[key]) == 4 and np.isfinite(history[key]).all()


def test_foot_skate_term_trains_and_is_off_in_the_paper_form(small, tmp_path):
    cfg = tiny_config(max_steps=2, losses=losses.LossWeights(foot_skate=1.0))
    history = T.train(cfg, small, tmp_path, progress=False)
    assert "foot_skate" in history and np.isfinite(history["foot_skate"]).all()
    assert "foot_skate" not in T.active_terms(tiny_config())
    assert "foot_skate" not in T.active_terms(recipe.apply_switches(cfg, no_physical=True))


def test_set_overrides_reach_nested_fields_and_name_bad_keys():
    cfg = T.apply_overrides(recipe.TrainConfig(), ["model.width=48", "losses.velocity=10", "lr=1e-4",
                                               "model.width_mult=[1,2]", "model.preconditioning=edm",
                                               "model.prediction=x0"])
    assert (cfg.model.width, cfg.losses.velocity, cfg.lr, cfg.model.width_mult) == (48, 10.0, 1e-4, (1, 2))
    assert cfg.model.preconditioning == "edm" and isinstance(cfg.losses.velocity, float)
    with pytest.raises(SmlibError, match="unknown key 'widht'"):
        T.apply_overrides(recipe.TrainConfig(), ["model.widht=3"])
    with pytest.raises(SmlibError, match="expected KEY=VALUE"):
        T.apply_overrides(recipe.TrainConfig(), ["model.width"])


def test_augmented_runs_resume_bit_for_bit_and_see_more_windows(small, tmp_path):
    """Every-frame crops, mirror images and R1: the draws stay a function of (seed, rank, step)."""
    cfg = tiny_config(max_steps=4, checkpoint_every=2, random_crops=True, mirror=True, r1_gamma=5.0)
    plain, augmented = T._training_tensors(small), T._training_tensors(small, cfg)
    assert len(augmented["x"]) > 4 * len(plain["x"])  # 16 stride-8 windows -> every start, twice
    T.train(cfg, small, tmp_path / "straight", progress=False)
    T.train(dataclasses.replace(cfg, max_steps=2), small, tmp_path / "resumed", progress=False)
    history = T.train(cfg, small, tmp_path / "resumed", resume=True, progress=False)
    a, b = (runs.load_checkpoint(tmp_path / name) for name in ("straight", "resumed"))
    for key in ("model", "ema", "disc", "opt", "disc_opt"):
        assert states_equal(a[key], b[key]), key
    assert np.all(np.array(history["r1"]) > 0)
    T.train(dataclasses.replace(cfg, r1_gamma=0.0), small, tmp_path / "off", progress=False)
    assert not states_equal(a["disc"], runs.load_checkpoint(tmp_path / "off")["disc"])  # the penalty trains D


def test_r1_penalty_is_half_gamma_times_the_squared_input_gradient():
    weight = torch.tensor([[0.5, -2.0], [1.0, 0.0]], requires_grad=True)  # D(x) = per-patch x^T w, 2 patches
    x = torch.randn(3, 2, 2, requires_grad=True)
    d_real = (x * weight).sum(dim=1)  # [B, 2 patches]
    penalty = T.r1_penalty(d_real, [x], gamma=4.0)
    # the patch mean's gradient is w / 2 for every clip: |w / 2|^2 = (0.25 + 4 + 1) / 4
    assert penalty.item() == pytest.approx(0.5 * 4.0 * 5.25 / 4)
    penalty.backward()  # the graph is kept, so the penalty trains D: d/dw (gamma / 2 |w / 2|^2) = gamma w / 4
    torch.testing.assert_close(weight.grad, weight.detach())
