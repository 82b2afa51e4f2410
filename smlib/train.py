"""The training loop of the multi-task denoiser (paper Eq. 12, Table 1).

One step, for a batch of normalised windows ``x [B,128,T]`` (``loss_terms``):

1. split off the active rotation channels and the clean root ``[B,4,T]``; a model without heads
   (a baseline) diffuses ``cat(rot, root)`` instead (``smlib.layout``);
2. draw ``t`` (uniform or antithetic) and noise, and diffuse (Eq. 7);
3. the denoiser predicts eps | x0 | v (``ModelConfig.prediction``) plus root and contact heads,
   with each label replaced by the null label 10% of the time (classifier-free guidance);
4. ``x0_hat`` is recovered from the prediction (Eq. 8) and every enabled term of Eq. 12 is
   computed: noise, root, foot, velocity and acceleration on ``x0_hat`` (reference bug B1
   fixed; each clip weighted by alpha_bar_t), and the generator's adversarial term
   ``(D(fake) - 1)^2`` (B2 fixed);
5. the discriminator takes its own LSGAN step on real vs detached fake. Real and generated clips
   reach it in the same form (B14 and decision D8): rotations clamped to +-``clip_x0`` on both
   sides, the root as decoded, contacts as exact 0/1 (the generated ones through a
   straight-through estimator, so the contact head still gets a gradient);
6. the EMA copy of the denoiser is updated with the reference warm-up.

Every draw of a step (batch order, timesteps, noise, label dropout, dropout) is a pure function
of ``(seed, rank, step)``, so an interrupted run resumed from its checkpoint equals the
uninterrupted run bit for bit on CPU. The same code runs under ``torchrun`` with
DistributedDataParallel (gloo on CPU, nccl on GPU); rank 0 writes the files.

Run folder: ``config.json``, ``history.csv`` (one row per ``log_every`` steps: the mean of each
loss term, the discriminator's loss and mean scores, lr, clips/s, wall time) and
``checkpoint.pt`` (``smlib.runs``). Taught in notebooks/05.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import dataclasses
import io
import json
import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm.auto import tqdm

from smlib import losses
from smlib.data import PreparedData, XiaDataset, load_dataset
from smlib.diffusion import Diffusion, drop_labels
from smlib.features import foot_positions
from smlib.errors import CheckpointError, DataError, SmlibError, TrainingError
from smlib.files import atomic_write_json, atomic_write_text, to_storable
from smlib.layout import n_diffused
from smlib.models import Denoiser, Discriminator, ModelConfig
from smlib.normalize import Normalizer
from smlib.skeleton import FOOT_JOINTS
from smlib.windows import augmented_windows
from smlib.recipe import TrainConfig, config_differences
from smlib.runs import (
    CHECKPOINT_FORMAT, CHECKPOINT_NAME, load_checkpoint, parameter_digest, read_history_rows, save_checkpoint,
)

__all__ = [
    "active_terms", "EpochBatches", "EMA", "hard_contacts", "discriminator_input", "loss_terms", "label_counts",
    "train", "apply_overrides", "r1_penalty",
]


def active_terms(cfg: TrainConfig) -> list[str]:
    """The generator's loss terms ``cfg`` computes (``TrainConfig.active_terms``)."""
    return cfg.active_terms()


# ----------------------------------------------------------------------------- data order


def _seed_of(*parts: int) -> int:
    """A 63-bit seed that is a hash of the integers ``parts`` (independent streams)."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(2, np.uint64)[0] >> 1)


class EpochBatches:
    """Batch indices as a pure function of the step, so the data order survives a resume.

    Epoch ``e`` shuffles all ``n`` windows with a permutation seeded by ``(seed, e)``
    (reshuffled every epoch: reference bug B12 fixed); rank ``r`` of ``world`` takes every
    ``world``-th index like DistributedSampler; incomplete batches are dropped.
    """

    def __init__(self, n: int, batch_size: int, seed: int, rank: int = 0, world: int = 1):
        self.n, self.batch_size, self.seed, self.rank, self.world = n, batch_size, seed, rank, world
        self.per_rank = n // world
        self.batches_per_epoch = self.per_rank // batch_size
        if self.batches_per_epoch == 0:
            raise DataError(f"the training data has {n} windows, fewer than one batch of "
                            f"{batch_size * world} ({world} rank(s) x {batch_size}); add clips or "
                            f"lower the batch size")
        self._epoch, self._shard = -1, torch.empty(0, dtype=torch.long)

    def position(self, step: int) -> tuple[int, int]:
        """(epoch, batch within the epoch) of ``step``."""
        return divmod(step, self.batches_per_epoch)

    def __call__(self, step: int) -> torch.Tensor:
        epoch, batch = self.position(step)
        if epoch != self._epoch:
            generator = torch.Generator().manual_seed(_seed_of(self.seed, epoch))
            order = torch.randperm(self.n, generator=generator)
            self._epoch, self._shard = epoch, order[self.rank : self.per_rank * self.world : self.world]
        return self._shard[batch * self.batch_size : (batch + 1) * self.batch_size]


def _training_tensors(data: PreparedData, cfg: TrainConfig | None = None) -> dict[str, torch.Tensor]:
    """All training windows, stacked: ``x [N,128,T]``, ``contacts [N,4,T]``, ``style/content [N]``.

    With ``cfg.random_crops`` or ``cfg.mirror`` they are ``windows.augmented_windows`` of the
    clips the training windows come from, normalised by the data's normaliser (fit on the
    stride-8 windows)."""
    if cfg is not None and (cfg.random_crops or cfg.mirror):
        windows = augmented_windows(data.clips, data.clip_styles, data.clip_contents,
                                    np.unique(data.train.clips), crops=cfg.random_crops,
                                    mirror=cfg.mirror, quaternion_signs=data.quaternion_signs)
        dataset = XiaDataset(windows, data.normalizer)
    else:
        dataset = data.dataset("train")
    return {"x": dataset.x, "contacts": dataset.contacts, "style": dataset.styles,
            "content": dataset.contents}


# ----------------------------------------------------------------------------- EMA


class EMA:
    """Exponential moving average of a model's weights, with the reference's warm-up
    ``decay_n = min(decay, (1 + n) / (10 + n))`` after ``n`` updates. Sampling uses these weights.
    Taught in notebooks/05, section 2."""

    def __init__(self, model: nn.Module, decay: float):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.decay = decay

    @torch.no_grad()
    def update(self, model: nn.Module, n: int) -> None:
        decay = min(self.decay, (1 + n) / (10 + n))
        for averaged, current in zip(self.model.parameters(), model.parameters()):
            averaged.lerp_(current.detach(), 1.0 - decay)
        for averaged, current in zip(self.model.buffers(), model.buffers()):
            averaged.copy_(current)


# ----------------------------------------------------------------------------- the step


@dataclass
class _Parts:
    """Everything a training step touches: networks (plain, and wrapped for DDP or
    ``torch.compile``), their optimisers, the EMA copy, the diffusion and the normaliser."""

    cfg: TrainConfig
    model: nn.Module  # DDP-wrapped and/or compiled when asked for
    core: Denoiser  # the plain denoiser
    disc: nn.Module | None  # DDP-wrapped when distributed; None without adversarial loss
    disc_core: Discriminator | None
    opt: torch.optim.Optimizer
    disc_opt: torch.optim.Optimizer | None
    ema: EMA
    diffusion: Diffusion
    normalizer: Normalizer
    device: torch.device
    amp: bool


def _autocast(parts: _Parts) -> contextlib.AbstractContextManager:
    if parts.amp:
        return torch.autocast(device_type=parts.device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def _target(diffusion: Diffusion, kind: str, x0: torch.Tensor, noise: torch.Tensor,
            t: torch.Tensor) -> torch.Tensor:
    """What the network's main output is trained to match (Eq. 4 for eps)."""
    if kind == "eps":
        return noise
    return x0 if kind == "x0" else diffusion.v_target(x0, t, noise)


def hard_contacts(logits: torch.Tensor) -> torch.Tensor:
    """Contacts as exact 0/1 in the forward pass, with the gradient of ``sigmoid(logits)``.

    A straight-through estimator: the discriminator sees generated contacts in the same form as
    real ones (0/1), so it cannot tell them apart by their softness alone (decision D8).
    """
    soft = torch.sigmoid(logits)
    return (logits > 0).to(soft.dtype) + soft - soft.detach()


def discriminator_input(x0: torch.Tensor, root: torch.Tensor | None, contacts: torch.Tensor | None, clip: float,
                        multitask: bool) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """One side of what D judges (Eq. 11), real or generated in the same form (decision D8):
    rotations clamped to ``+-clip``, the normalised root and 0/1 contacts (a generated clip's
    through ``hard_contacts``); a model without heads is judged on its diffused channels alone."""
    x0 = x0.clamp(-clip, clip)
    return (x0, root, contacts) if multitask else (x0, None, None)


def loss_terms(parts: _Parts, batch: dict[str, torch.Tensor], generator: torch.Generator
               ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """The generator's loss terms (those ``cfg.active_terms()`` lists) and the discriminator's.

    ``batch``: ``x [B,128,T]`` normalised, ``contacts [B,4,T]`` 0/1, ``style``, ``content [B]``.
    Every draw comes from the CPU ``generator``, so a step is reproducible on any device.
    Returns ``(terms, disc)``: ``disc`` is empty without a discriminator, else ``loss`` (Eq. 11,
    what D minimises) and the mean scores ``real`` and ``fake`` (for the history).
    """
    cfg, core = parts.cfg, parts.core
    names = cfg.active_terms()
    multitask = core.cfg.multitask
    x0, root = parts.normalizer.diffused_channels(batch["x"], multitask)  # [B,D,T], [B,4,T]
    contacts, style, content = batch["contacts"], batch["style"], batch["content"]
    t = parts.diffusion.sample_timesteps(len(x0), generator=generator,
                                         antithetic=cfg.timestep_sampling == "antithetic")
    noise = torch.randn(x0.shape, generator=generator)
    style_in, content_in = drop_labels(style.cpu(), content.cpu(), cfg.p_drop_style, cfg.p_drop_content,
                                       generator, core.null_style, core.null_content)
    t, noise, style_in, content_in = (v.to(parts.device) for v in (t, noise, style_in, content_in))

    x_t = parts.diffusion.q_sample(x0, t, noise)
    with _autocast(parts):
        out = parts.model(x_t, t, style_in, content_in)
    out = {k: v.float() for k, v in out.items()}
    pred = out[core.prediction]
    x0_hat = parts.diffusion.convert(pred, x_t, t, core.prediction, "x0")  # Eq. 8

    target = _target(parts.diffusion, core.prediction, x0, noise, t)
    terms = {"noise": losses.noise_loss(pred, target, weight=core.loss_weight(t))}
    if "root" in names:
        steps = ((out["root_velocity"], parts.normalizer.root_velocity(root, core.cfg.root_frame))
                 if "root_velocity" in out else ())
        terms["root"] = losses.root_loss(out["root"], root, *steps)
    if "foot" in names:
        terms["foot"] = losses.foot_contact_loss(out["contacts"], contacts, kind=cfg.losses.foot_kind)
    # Eqs. 9-10 on x0_hat (B1 fixed). Eq. 8 amplifies eps errors by 1/sqrt(alpha_bar_t) (~160
    # at t=999), so "alpha_bar" weights each clip by alpha_bar_t, i.e. uses sqrt(alpha_bar_t)
    # x0_hat: Eqs. 9-10 at small t, O(1) at large t (decision D9); "snr" weights by
    # alpha_bar_t / (1 - alpha_bar_t), in step with a preconditioned model's noise term (its
    # 1 / c_out^2), so the terms keep their weight relative to it at every t; "none" is the
    # literal formula.
    if "velocity" in names or "acceleration" in names:
        physical, reference = x0_hat, (x0 if cfg.losses.physical_target == "data" else None)
        if cfg.physical_weighting != "none":
            a, b = parts.diffusion.signal_noise_scales(t, x0_hat)
            scale = a if cfg.physical_weighting == "alpha_bar" else a / b
            physical, reference = scale * x0_hat, None if reference is None else scale * reference
        if "velocity" in names:
            terms["velocity"] = losses.velocity_loss(physical, reference)
        if "acceleration" in names:
            terms["acceleration"] = losses.acceleration_loss(physical, reference)
    decoded_root = None
    if multitask and ("foot_skate" in names or "adversarial" in names):
        decoded_root = parts.normalizer.root_from_head(out["root"], out.get("root_velocity"), core.cfg.root_frame)
    if "foot_skate" in names:  # the estimate's legs against the clip's contacts (decision D10)
        legs = parts.normalizer.joint_rotations(x0_hat, max(FOOT_JOINTS) + 1)  # [B, T, 11, 4]
        feet = foot_positions(legs, parts.normalizer.root_raw(decoded_root).transpose(1, 2))
        weight = parts.diffusion.gather("alphas_cumprod", t, x0_hat).reshape(-1)
        terms["foot_skate"] = losses.foot_skate_loss(feet, contacts, weight)
    if "adversarial" not in names:
        return terms, {}

    # The discriminator judges (rotations, root, contacts) together (Eq. 11) under the clip's
    # true labels, real and generated in the same form (step 5 of the module docstring).
    fake = discriminator_input(x0_hat, decoded_root, hard_contacts(out["contacts"]) if multitask else None,
                               cfg.clip_x0, multitask)
    real = discriminator_input(x0, root, contacts, cfg.clip_x0, multitask)
    parts.disc_core.requires_grad_(False)  # the generator's term must not train D
    with _autocast(parts):
        d_fake = parts.disc_core(*fake, style, content)
    parts.disc_core.requires_grad_(True)
    terms["adversarial"] = losses.generator_adversarial_loss(d_fake.float())  # (D(fake)-1)^2, B2

    if cfg.r1_gamma > 0:  # D's gradient at the real clips is penalised: they become leaves
        real = tuple(None if r is None else r.detach().requires_grad_(True) for r in real)
    both = [None if r is None else torch.cat([r, f.detach()]) for r, f in zip(real, fake)]
    with _autocast(parts):
        d_both = parts.disc(*both, torch.cat([style, style]), torch.cat([content, content]))
    d_real, d_fake_detached = d_both.float().chunk(2)
    disc = {"loss": losses.discriminator_loss(d_real, d_fake_detached),
            "real": d_real.detach().mean(), "fake": d_fake_detached.detach().mean()}
    if cfg.r1_gamma > 0:
        disc["r1"] = r1_penalty(d_real, [r for r in real if r is not None], cfg.r1_gamma)
    return terms, disc


def r1_penalty(d_real: torch.Tensor, inputs: list[torch.Tensor], gamma: float) -> torch.Tensor:
    """R1 (Mescheder et al. 2018): ``gamma / 2 * E_clips |grad_inputs mean_patches D(real)|^2``.

    ``d_real [B, P]``: D's patch scores of the real clips; ``inputs``: the real tensors D saw
    (``[B, C, T]`` each, leaves that require grad). The graph is kept, so the penalty trains D:
    it flattens D around the training clips, so that it cannot single them out by memory.
    """
    grads = torch.autograd.grad(d_real.mean(dim=1).sum(), inputs, create_graph=True)
    squared = sum(g.pow(2).flatten(1).sum(dim=1) for g in grads)  # [B]
    return 0.5 * gamma * squared.mean()


# ----------------------------------------------------------------------------- checkpoints


# ----------------------------------------------------------------------------- history


class _History:
    """Running means of the logged values, written to ``history.csv`` every ``log_every`` steps."""

    def __init__(self, path: Path | None, columns: list[str]):
        self.path, self.columns = path, ["step", *columns, "lr", "clips_per_s", "wall_s"]
        self.rows: list[dict[str, float]] = []
        self._sums = np.zeros(len(columns))
        self._count = 0

    def restore(self, upto_step: int) -> float:
        """Keep the rows up to ``upto_step`` (a resumed run drops rows logged after its
        checkpoint); returns the wall time already spent."""
        if self.path is None or not self.path.exists():
            self.rows = []
        else:
            self.rows = [r for r in read_history_rows(self.path) if r["step"] <= upto_step]
        self._rewrite()
        return self.rows[-1]["wall_s"] if self.rows else 0.0

    def add(self, values: list[float]) -> None:
        self._sums += values
        self._count += 1

    @property
    def pending(self) -> int:
        """Steps added since the last flush."""
        return self._count

    def flush(self, step: int, lr: float, clips_per_s: float, wall_s: float) -> dict[str, float]:
        means = self._sums / max(self._count, 1)
        row = {"step": step, **dict(zip(self.columns[1:-3], means.tolist())), "lr": lr,
               "clips_per_s": clips_per_s, "wall_s": wall_s}
        self.rows.append(row)
        self._sums[:], self._count = 0.0, 0
        if self.path is not None:
            with open(self.path, "a", newline="") as f:
                csv.DictWriter(f, self.columns).writerow(row)
        return row

    def _rewrite(self) -> None:
        if self.path is None:
            return
        text = io.StringIO()
        writer = csv.DictWriter(text, self.columns)
        writer.writeheader()
        writer.writerows(self.rows)
        atomic_write_text(self.path, text.getvalue())

    def as_columns(self) -> dict[str, list[float]]:
        return {c: [row[c] for row in self.rows] for c in self.columns}


# ----------------------------------------------------------------------------- the loop


def _distributed_setup(cfg: TrainConfig) -> tuple[int, int, torch.device, bool]:
    """(rank, world size, device, whether we started the process group). torchrun sets the env."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local_rank = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    wants_cuda = cfg.device.startswith("cuda") or (cfg.device == "auto" and torch.cuda.is_available())
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise SmlibError(f"device {cfg.device!r} requested but CUDA is not available; use cpu or auto")
    if wants_cuda:
        index = local_rank if world > 1 or cfg.device == "auto" else torch.device(cfg.device).index
        device = torch.device("cuda", index or 0)
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    started = False
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        started = True
    return rank, world, device, started


def _prepare_out_dir(out_dir: Path, resume: bool, overwrite: bool) -> bool:
    """Check the run folder before any work; returns whether a checkpoint exists to resume."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / f".write_test.{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as error:
        raise CheckpointError(f"run folder {out_dir} is not writable: {error}") from error
    exists = (out_dir / CHECKPOINT_NAME).exists()
    if exists and not (resume or overwrite):
        raise CheckpointError(f"{out_dir} already holds a run ({CHECKPOINT_NAME}); pass "
                              f"resume=True (--resume) to continue it or choose another folder")
    return exists and resume


def label_counts(data: PreparedData, model_cfg: ModelConfig) -> torch.Tensor:
    """Training windows per (style, content) pair ``[n_styles, n_contents]``: which pairs the model saw."""
    counts = np.zeros((model_cfg.n_styles, model_cfg.n_contents), np.int64)
    np.add.at(counts, (data.train.styles, data.train.contents), 1)
    return torch.from_numpy(counts)


def _check_labels(tensors: dict[str, torch.Tensor], model_cfg: ModelConfig) -> None:
    """Validate every training label once, before the loop (the model does not check them)."""
    for key, limit in (("style", model_cfg.n_styles), ("content", model_cfg.n_contents)):
        bad = tensors[key][(tensors[key] < 0) | (tensors[key] >= limit)]
        if len(bad):
            raise DataError(f"training {key} label {int(bad[0])} outside 0..{limit - 1} "
                            f"(the model has {limit} {key} classes)")


def train(cfg: TrainConfig, data: PreparedData | str | os.PathLike, out_dir: str | os.PathLike,
          resume: bool = False, progress: bool = True, overwrite: bool = False
          ) -> dict[str, list[float]]:
    """Train the denoiser (and discriminator) described by ``cfg`` on ``data``'s train windows.

    Writes ``config.json``, ``history.csv`` and ``checkpoint.pt`` into ``out_dir`` (rank 0 only)
    and returns the history as columns. ``resume=True`` continues from ``out_dir``'s checkpoint
    (bit-exact on CPU) and starts fresh if there is none; ``overwrite=True`` replaces an existing
    run. A non-finite loss raises TrainingError and leaves the last good checkpoint in place.
    """
    cfg.validate()
    if not isinstance(data, PreparedData):
        data = load_dataset(data, progress=progress)
    out_dir = Path(out_dir)
    tensors = _training_tensors(data, cfg)
    n_channels = n_diffused(len(data.normalizer.active), cfg.model.multitask)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, n_channels=n_channels))
    _check_labels(tensors, cfg.model)

    rank, world, device, started_group = _distributed_setup(cfg)
    try:
        if cfg.batch_size % world:
            raise SmlibError(f"batch_size {cfg.batch_size} is not divisible by the {world} ranks")
        batches = EpochBatches(len(tensors["x"]), cfg.batch_size // world, cfg.seed, rank, world)
        can_resume = _prepare_out_dir(out_dir, resume, overwrite) if rank == 0 else False
        if world > 1:  # every rank must agree on whether to resume
            flag = [can_resume]
            dist.broadcast_object_list(flag, src=0)
            can_resume = flag[0]
        ckpt = _load_for_resume(out_dir, cfg, data) if can_resume else None
        # the caller's global RNG state is left as it was (model init and dropout use it)
        with torch.random.fork_rng(devices=[device.index] if device.type == "cuda" else []):
            return _run(cfg, data, tensors, batches, out_dir, ckpt, rank, world, device, progress)
    finally:
        if started_group:
            dist.destroy_process_group()


def _load_for_resume(out_dir: Path, cfg: TrainConfig, data: PreparedData) -> dict[str, Any]:
    ckpt = load_checkpoint(out_dir / CHECKPOINT_NAME)
    if ckpt.get("model") is None or "opt" not in ckpt:
        raise CheckpointError(f"{out_dir / CHECKPOINT_NAME} is a slim checkpoint for sampling "
                              f"(export_for_sampling); resume from the full run folder instead")
    differences = config_differences(ckpt["config"], cfg.to_dict())
    if differences:
        raise CheckpointError(f"{out_dir / CHECKPOINT_NAME} was trained with another config; "
                              f"differences: {'; '.join(differences)}")
    if ckpt["data_hash"] != data.data_hash or ckpt["data_split"] != data.split_name:
        raise CheckpointError(f"{out_dir / CHECKPOINT_NAME} was trained on other data (hash "
                              f"{ckpt['data_hash'][:12]}, split {ckpt['data_split']!r} vs "
                              f"{data.data_hash[:12]}, {data.split_name!r})")
    return ckpt


def _adam(parameters, lr: float, cfg: TrainConfig) -> torch.optim.Adam:
    # fused: one kernel per parameter instead of a chain of small ops (decision D11); the
    # same algorithm, deterministic, so resume stays bit-exact.
    return torch.optim.Adam(parameters, lr=lr, betas=cfg.betas, eps=cfg.eps, fused=True)


def _build(cfg: TrainConfig, normalizer: Normalizer, device: torch.device, world: int,
           ckpt: dict[str, Any] | None) -> tuple[_Parts, int]:
    """Networks, optimisers and EMA, restored from ``ckpt`` if given; returns the start step."""
    torch.manual_seed(cfg.seed)  # identical initial weights on every rank (inside fork_rng)
    diffusion = Diffusion(cfg.schedule, cfg.num_timesteps)
    core = Denoiser(cfg.model, diffusion).to(device)
    use_disc = "adversarial" in cfg.active_terms()
    disc_core = Discriminator(cfg.model).to(device) if use_disc else None
    opt = _adam(core.parameters(), cfg.lr, cfg)
    disc_opt = _adam(disc_core.parameters(), cfg.disc_lr, cfg) if use_disc else None
    ema = EMA(core, cfg.ema_decay)
    start = 0
    if ckpt is not None:
        core.load_state_dict(ckpt["model"])
        ema.model.load_state_dict(ckpt["ema"])
        opt.load_state_dict(ckpt["opt"])
        if use_disc:
            disc_core.load_state_dict(ckpt["disc"])
            disc_opt.load_state_dict(ckpt["disc_opt"])
        start = ckpt["step"]  # no RNG state to restore: every step reseeds its draws from (seed, rank, step)

    model, disc = core, disc_core
    if world > 1:
        ids = [device.index] if device.type == "cuda" else None
        # a head that no loss reaches (e.g. --no-root without D) gets no gradient
        unused = cfg.model.multitask and not use_disc and not {"root", "foot"} <= set(cfg.active_terms())
        model = nn.parallel.DistributedDataParallel(core, device_ids=ids, find_unused_parameters=unused)
        if use_disc:
            disc = nn.parallel.DistributedDataParallel(disc_core, device_ids=ids)
    if cfg.compile:
        model = torch.compile(model)
    parts = _Parts(cfg, model, core, disc, disc_core, opt, disc_opt, ema, diffusion, normalizer, device, cfg.amp)
    return parts, start


def _update(parts: _Parts, total: torch.Tensor, d_loss: torch.Tensor | None, step: int) -> None:
    """One optimiser step of the denoiser and of the discriminator, then the EMA."""
    parts.opt.zero_grad(set_to_none=True)
    total.backward()
    if parts.cfg.grad_clip:
        nn.utils.clip_grad_norm_(parts.core.parameters(), parts.cfg.grad_clip)
    parts.opt.step()
    if d_loss is not None:
        parts.disc_opt.zero_grad(set_to_none=True)
        d_loss.backward()
        parts.disc_opt.step()
    parts.ema.update(parts.core, step)


def _checkpoint_state(parts: _Parts, step: int, data: PreparedData, batches: EpochBatches,
                      world: int) -> dict[str, Any]:
    """The checkpoint dict (docs/design.md); under DDP it gathers every rank's parameter digest
    (so it must be called on all ranks)."""
    digests = [parameter_digest(parts.core)]
    if world > 1:
        digests = [None] * world
        dist.all_gather_object(digests, parameter_digest(parts.core))
        if len(set(digests)) > 1:
            warnings.warn(f"step {step}: DDP ranks hold different parameters: {digests}")
    epoch, batch = batches.position(step)
    has_disc = parts.disc_core is not None
    return {
        "format_version": CHECKPOINT_FORMAT, "step": step, "model": parts.core.state_dict(),
        "ema": parts.ema.model.state_dict(),
        "disc": parts.disc_core.state_dict() if has_disc else None,
        "opt": parts.opt.state_dict(), "disc_opt": parts.disc_opt.state_dict() if has_disc else None,
        "data_position": {"seed": parts.cfg.seed, "epoch": epoch, "batch": batch,
                                         "world_size": world},
        "config": parts.cfg.to_dict(), "normalizer": to_storable(data.normalizer.to_dict()),
        "data_hash": data.data_hash, "data_split": data.split_name, "quaternion_signs": data.quaternion_signs,
        "label_counts": label_counts(data, parts.cfg.model), "param_digests": digests,
    }


def _run(cfg: TrainConfig, data: PreparedData, tensors: dict[str, torch.Tensor],
         batches: EpochBatches, out_dir: Path, ckpt: dict[str, Any] | None, rank: int, world: int,
         device: torch.device, progress: bool) -> dict[str, list[float]]:
    parts, start = _build(cfg, data.normalizer, device, world, ckpt)
    tensors = {k: v.to(device) for k, v in tensors.items()}
    disc_columns = ["disc", "d_real", "d_fake"] if parts.disc is not None else []
    disc_columns += ["r1"] if parts.disc is not None and cfg.r1_gamma > 0 else []
    columns = [*cfg.active_terms(), "total", *disc_columns]
    is_writer = rank == 0
    history = _History(out_dir / "history.csv" if is_writer else None, columns)
    wall_offset = history.restore(start) if is_writer else 0.0
    if is_writer:
        atomic_write_json(out_dir / "config.json", cfg.to_dict())
    ckpt_path = out_dir / CHECKPOINT_NAME
    saved_step = start if ckpt is not None else None

    bar = tqdm(total=cfg.max_steps, initial=start, desc="train", dynamic_ncols=True,
               disable=not progress or not is_writer)
    generator = torch.Generator()
    t0 = window_start = time.perf_counter()
    parts.core.train()
    try:
        for step in range(start, cfg.max_steps):
            batch = {k: v[batches(step).to(device)] for k, v in tensors.items()}
            generator.manual_seed(_seed_of(cfg.seed, rank, step, 1))  # t, noise, label dropout
            torch.manual_seed(_seed_of(cfg.seed, rank, step, 2))  # the model's own dropout
            terms, disc = loss_terms(parts, batch, generator)
            total, _ = losses.total_loss(terms, cfg.losses)

            logged = {**terms, "total": total, "disc": disc.get("loss"), "d_real": disc.get("real"),
                      "d_fake": disc.get("fake"), "r1": disc.get("r1")}
            values = torch.stack([logged[c].detach().float() for c in columns])
            if world > 1:  # every rank sees the same values, so all stop together on a NaN
                dist.all_reduce(values)
                values /= world
            values = values.tolist()
            bad = [f"{name}={v}" for name, v in zip(columns, values) if not math.isfinite(v)]
            if bad:  # checked before any update, so nothing of this step is kept
                kept = (f"the last good checkpoint (step {saved_step}) is kept in {ckpt_path}"
                        if saved_step is not None else "no checkpoint was written")
                raise TrainingError(f"step {step + 1}: non-finite loss term(s) {', '.join(bad)}; "
                                    f"training stopped; {kept}")
            d_loss = disc["loss"] + disc["r1"] if "r1" in disc else disc.get("loss")
            _update(parts, total, d_loss, step)

            history.add(values)
            done = step + 1
            bar.update(1)
            if done % cfg.log_every == 0 or done == cfg.max_steps:
                now = time.perf_counter()
                clips_per_s = history.pending * cfg.batch_size / max(now - window_start, 1e-9)
                row = history.flush(done, parts.opt.param_groups[0]["lr"], clips_per_s,
                                    wall_offset + now - t0)
                window_start = now
                bar.set_postfix({k: f"{row[k]:.3g}" for k in ("total", "noise", "disc") if k in row})
            if done % cfg.checkpoint_every == 0 or done == cfg.max_steps:
                state = _checkpoint_state(parts, done, data, batches, world)
                if is_writer:
                    save_checkpoint(ckpt_path, state)
                saved_step = done
    finally:
        bar.close()
    return history.as_columns() if is_writer else {}


# ----------------------------------------------------------------------------- config overrides


def _parse_value(text: str, current: Any) -> Any:
    """A ``--set`` value as JSON (numbers, true/false, lists), else as the string itself."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = text
    if isinstance(current, tuple) and isinstance(value, list):
        return tuple(value)
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def apply_overrides(cfg: TrainConfig, assignments: list[str]) -> TrainConfig:
    """``cfg`` with ``["model.width=48", "lr=1e-4"]``-style assignments applied (SmlibError names a bad key)."""
    values = cfg.to_dict()
    for assignment in assignments:
        key, sep, text = assignment.partition("=")
        if not sep:
            raise SmlibError(f"--set {assignment!r}: expected KEY=VALUE, e.g. model.width=48")
        *path, leaf = key.strip().split(".")
        node, typed = values, dataclasses.asdict(cfg)
        for part in path:
            if not isinstance(node.get(part), dict):
                raise SmlibError(f"--set {key}: {part!r} is not a config section; sections: model, losses")
            node, typed = node[part], typed[part]
        if leaf not in node:
            raise SmlibError(f"--set {key}: unknown key {leaf!r}; valid keys here: {', '.join(sorted(node))}")
        node[leaf] = _parse_value(text.strip(), typed[leaf])
    return TrainConfig.from_dict(values)
