"""The multi-task denoiser (a 1-D temporal U-Net with three heads) and the discriminator.

Paper section 3.3 (Figs. 4-5). The denoiser sees the noised active rotation channels
``x_t [B, C, T]`` (C = 104 on the 56-file data), the diffusion step ``t`` and the style and
content labels, and predicts three things from one shared trunk:

- its diffusion target (``"eps"``, ``"x0"`` or ``"v"``, ``ModelConfig.prediction``), Eq. 4;
- the clean root trajectory ``root [B, 4, T]`` (normalised x, y, z, yaw), Eq. 6;
- foot-contact logits ``contacts [B, 4, T]`` (left ankle, left toe, right ankle, right toe), Eq. 5.

The U-Net is 1-D over time: each rotation channel is a feature, time is the axis that is
convolved, halved and attended over. (The reference folds the 124 channels into a 2-D
[4, 31, T] image whose planes are not quaternion components, B17; we do not.) Every residual
block is conditioned by FiLM (scale and shift of its normalised activations) from one vector,
the sum of the timestep embedding and learned style and content embeddings. Label ``n_styles``
and ``n_contents`` are the null labels of classifier-free guidance.

The discriminator (Eq. 11) is a small conditional 1-D PatchGAN that scores whether rotations,
root and contacts fit together as one natural clip.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from smlib.config import dataclass_from_dict
from smlib.diffusion import PREDICTIONS, Diffusion, _host_checks
from smlib.errors import SmlibError
from smlib.layout import N_CONTACT, N_ROOT

__all__ = [
    "PRECONDITIONINGS", "FINDLAY_NETWORK", "ModelConfig", "timestep_embedding", "ResBlock", "SelfAttention",
    "Stage", "Denoiser", "Discriminator", "count_parameters", "model_summary",
]

PRECONDITIONINGS = ("none", "edm")


#: The simpler network of the Findlay et al. (2022) baseline: no heads, no attention.
FINDLAY_NETWORK = dict(multitask=False, attention_levels=(), mid_attention=False)


@dataclass
class ModelConfig:
    """Sizes of the denoiser and the discriminator. ``ModelConfig.preset("cpu" | "gpu")``.

    The U-Net has ``len(width_mult)`` levels; level ``i`` runs at ``T / 2**i`` frames with
    ``width * width_mult[i]`` channels. Clips of any length work: the model pads ``T`` up to a
    multiple of ``2**(levels - 1)`` by repeating the edge frame and crops the outputs back.

    ``multitask=False`` drops the root and contact heads (the DDPM and Findlay et al. baselines);
    such a model returns only its prediction. To still generate a root trajectory, diffuse the
    4 root channels with the rotations (``n_channels = C + 4``).
    """

    n_channels: int = 104  # active rotation channels C (set from the data)
    n_styles: int = 8
    n_contents: int = 6
    window: int = 32  # training clip length T (frames at 30 fps)
    prediction: str = "eps"  # what the main head predicts: "eps" | "x0" | "v"
    multitask: bool = True  # root and contact heads (paper section 3.3.1)
    width: int = 32
    width_mult: tuple[int, ...] = (1, 2, 4)
    blocks_per_level: int = 1
    attention_levels: tuple[int, ...] = ()  # levels with self-attention (besides the middle)
    mid_attention: bool = True  # self-attention between the two middle blocks
    n_heads: int = 4
    time_dim: int = 128  # sinusoidal timestep features
    cond_dim: int = 256  # width of the time + style + content conditioning vector
    head_width: int = 32  # hidden width of the root and contact heads
    skip_kernel: int = 9  # taps of the per-channel temporal filter on x_t (1 = a plain gain, 0 = none)
    preconditioning: str = "none"  # "none" | "edm": c_skip, c_out, c_in of Karras et al. (2022)
    sigma_data: float = 1.0  # EDM's data std (z-scores: 1)
    root_velocity: bool = True  # the root head also predicts per-frame root steps
    root_frame: str = "world"  # the frame of those steps: "world" | "local" (Normalizer.root_velocity)
    norm_groups: int = 8
    dropout: float = 0.0
    disc_width: int = 32
    disc_layers: int = 2  # stride-2 convs: T=32 gives 32 / 2**2 = 8 patch scores

    def __post_init__(self) -> None:
        self.width_mult = tuple(int(m) for m in self.width_mult)
        self.attention_levels = tuple(int(a) for a in self.attention_levels)
        if self.prediction not in PREDICTIONS:
            raise SmlibError(f"ModelConfig.prediction={self.prediction!r}; expected one of {PREDICTIONS}")
        if not 1 <= self.n_channels <= 132:
            raise SmlibError(f"ModelConfig.n_channels={self.n_channels}; expected 1..132 channels")
        if self.n_styles < 1 or self.n_contents < 1:
            raise SmlibError(f"need >= 1 style and content, got {self.n_styles}, {self.n_contents}")
        if not self.width_mult or min(self.width_mult) < 1:
            raise SmlibError(f"ModelConfig.width_mult={self.width_mult}; expected positive ints")
        bad = [a for a in self.attention_levels if not 0 <= a < len(self.width_mult)]
        if bad:
            raise SmlibError(f"attention_levels {bad} outside 0..{len(self.width_mult) - 1}")
        attended = set(self.attention_levels) | ({len(self.width_mult) - 1} if self.mid_attention else set())
        for level in sorted(attended):
            if (self.width * self.width_mult[level]) % self.n_heads:
                raise SmlibError(f"level {level} width {self.width * self.width_mult[level]} "
                                 f"not divisible by n_heads={self.n_heads}")
        if self.skip_kernel < 0 or (self.skip_kernel and self.skip_kernel % 2 == 0):
            raise SmlibError(f"ModelConfig.skip_kernel={self.skip_kernel}; expected 0 (none) or an odd number >= 1")
        if self.preconditioning not in PRECONDITIONINGS:
            raise SmlibError(f"ModelConfig.preconditioning={self.preconditioning!r}; expected one of {PRECONDITIONINGS}")
        if self.preconditioning != "none" and self.prediction != "x0":
            raise SmlibError(f"ModelConfig.preconditioning={self.preconditioning!r} makes the network output x0; "
                             f"set prediction='x0' (got {self.prediction!r})")
        if not self.sigma_data > 0:
            raise SmlibError(f"ModelConfig.sigma_data={self.sigma_data}; expected a positive number")
        if self.root_frame not in ("world", "local"):
            raise SmlibError(f"ModelConfig.root_frame={self.root_frame!r}; expected 'world' or 'local'")
        if self.time_dim % 2:
            raise SmlibError(f"ModelConfig.time_dim={self.time_dim}; expected an even number")

    @property
    def null_style(self) -> int:
        return self.n_styles

    @property
    def null_content(self) -> int:
        return self.n_contents

    @property
    def time_multiple(self) -> int:
        """Clips are padded internally to a multiple of this many frames."""
        return 2 ** (len(self.width_mult) - 1)

    @classmethod
    def preset(cls, name: str, baseline: str | None = None, **overrides) -> "ModelConfig":
        """``"cpu"``: 1.38M parameters, fast on a laptop; ``"gpu"``: 20.2M, the reference's scale.

        ``baseline="findlay"`` gives the simpler network of the Findlay et al. (2022) comparison:
        no heads and no self-attention. Keyword overrides (``n_channels=...``) are applied last.
        """
        presets = {
            "cpu": {},  # the field defaults
            "gpu": dict(width=128, blocks_per_level=2, n_heads=8, cond_dim=512, head_width=128,
                        norm_groups=32, disc_width=128, dropout=0.1),
        }
        if name not in presets:
            raise SmlibError(f"unknown model preset {name!r}; choose from {sorted(presets)}")
        values = dict(presets[name])
        if baseline == "findlay":
            values.update(FINDLAY_NETWORK)
        elif baseline is not None:
            raise SmlibError(f"unknown baseline {baseline!r}; choose from ['findlay'] or None")
        values.update(overrides)
        return cls(**values)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "ModelConfig":
        return dataclass_from_dict(cls, values)


def timestep_embedding(t: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """Sinusoidal features of the diffusion step, as in the Transformer's positions.

    ``t [B]`` (any numeric dtype) -> ``[B, dim]`` = ``[sin(t f_k), cos(t f_k)]`` with
    frequencies ``f_k = max_period ** (-k / (dim / 2))`` for ``k = 0 .. dim/2 - 1``.
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    angles = t.float()[:, None] * freqs[None, :]
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=1)


def _group_norm(channels: int, groups: int) -> nn.GroupNorm:
    return nn.GroupNorm(math.gcd(groups, channels), channels)


def _zero(module: nn.Module) -> nn.Module:
    """Zero a layer's parameters so a residual branch / head starts as the identity / zero."""
    for p in module.parameters():
        nn.init.zeros_(p)
    return module


class ResBlock(nn.Module):
    """norm -> SiLU -> conv -> norm -> FiLM(cond) -> SiLU -> conv, plus a (1x1) skip.

    ``x [B, C_in, T]``, ``cond [B, cond_dim]`` (already passed through SiLU) -> ``[B, C_out, T]``.
    The last conv is zero-initialised, so each block starts as its skip path.
    """

    def __init__(self, c_in: int, c_out: int, cond_dim: int, groups: int, dropout: float = 0.0):
        super().__init__()
        self.norm1 = _group_norm(c_in, groups)
        self.conv1 = nn.Conv1d(c_in, c_out, 3, padding=1)
        self.film = nn.Linear(cond_dim, 2 * c_out)
        self.norm2 = _group_norm(c_out, groups)
        self.dropout = nn.Dropout(dropout)
        self.conv2 = _zero(nn.Conv1d(c_out, c_out, 3, padding=1))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        scale, shift = self.film(cond)[:, :, None].chunk(2, dim=1)
        h = self.norm2(h) * (1 + scale) + shift
        h = self.conv2(self.dropout(F.silu(h)))
        return self.skip(x) + h


class SelfAttention(nn.Module):
    """Multi-head self-attention over time with a residual connection. ``[B, C, T] -> [B, C, T]``."""

    def __init__(self, channels: int, n_heads: int, groups: int):
        super().__init__()
        self.n_heads = n_heads
        self.norm = _group_norm(channels, groups)
        self.qkv = nn.Conv1d(channels, 3 * channels, 1)
        self.out = _zero(nn.Conv1d(channels, channels, 1))

    def forward(self, x: Tensor) -> Tensor:
        B, C, T = x.shape
        qkv = self.qkv(self.norm(x)).reshape(B, 3, self.n_heads, C // self.n_heads, T)
        q, k, v = qkv.transpose(-1, -2).unbind(1)  # each [B, heads, T, C / heads]
        h = F.scaled_dot_product_attention(q, k, v)  # [B, heads, T, C / heads]
        return x + self.out(h.transpose(-1, -2).reshape(B, C, T))


class Stage(nn.Module):
    """Residual blocks at one resolution, each optionally followed by self-attention."""

    def __init__(self, c_in: int, c_out: int, n_blocks: int, attention: bool, cfg: ModelConfig):
        super().__init__()
        self.blocks = nn.ModuleList(
            ResBlock(c_in if i == 0 else c_out, c_out, cfg.cond_dim, cfg.norm_groups, cfg.dropout)
            for i in range(n_blocks)
        )
        self.attentions = nn.ModuleList(
            SelfAttention(c_out, cfg.n_heads, cfg.norm_groups) if attention else nn.Identity()
            for _ in range(n_blocks)
        )

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        for block, attention in zip(self.blocks, self.attentions):
            x = attention(block(x, cond))
        return x


def _head(c_in: int, hidden: int, c_out: int) -> nn.Sequential:
    """A small conv head ``[B, c_in, T] -> [B, c_out, T]``; its last conv starts at zero."""
    return nn.Sequential(
        nn.Conv1d(c_in, hidden, 3, padding=1), nn.SiLU(), _zero(nn.Conv1d(hidden, c_out, 3, padding=1))
    )


class Denoiser(nn.Module):
    """The multi-task DDPM network: a 1-D U-Net over time with prediction, root and contact heads.

    ``forward(x_t [B, C, T], t [B] long, style [B] long, content [B] long)`` returns a dict:

    - ``self.prediction`` (``"eps" | "x0" | "v"``): ``[B, C, T]``, the diffusion target;
    - ``"root"``: ``[B, 4, T]``, normalised clean root x, y, z, yaw (absent if not multitask);
    - ``"contacts"``: ``[B, 4, T]``, foot-contact logits (absent if not multitask);
    - ``"root_velocity"``: ``[B, 4, T - 1]``, the root's per-frame steps in units of the
      normaliser's ``root_velocity_std`` (if ``cfg.root_velocity``; see
      ``Normalizer.integrate_root``, which turns root and steps into a smooth trajectory).

    ``style`` / ``content`` may be None, meaning the null label (unconditional).

    **Preconditioning** (``cfg.preconditioning="edm"``, Karras et al. 2022): the network ``F``
    sees ``c_in x_t`` and the output is ``x0_hat = c_skip x_t + c_out F``, with the coefficients
    of ``preconditioning`` (which needs the noise schedule: pass ``diffusion``). As the noise
    vanishes ``c_skip -> 1`` and ``c_out -> 0``, so the estimate tends to the input itself: a
    model that can copy a clean clip by construction. Taught in notebooks/03, section 4.
    """

    def __init__(self, cfg: ModelConfig, diffusion: Diffusion | None = None):
        super().__init__()
        self.cfg = cfg
        self.prediction = cfg.prediction  # read by the samplers
        self.null_style, self.null_content = cfg.null_style, cfg.null_content  # read by guidance
        if cfg.preconditioning != "none":
            if diffusion is None:
                raise SmlibError("a preconditioned Denoiser needs the noise schedule: Denoiser(cfg, diffusion)")
            # a = sqrt(alpha_bar) and b = sqrt(1 - alpha_bar), computed in float64: 1 - alpha_bar
            # in float32 loses three digits at the smallest t, where c_out = b matters most
            self.register_buffer("signal", diffusion.sqrt_alphas_cumprod.float(), persistent=False)
            self.register_buffer("noise", diffusion.sqrt_one_minus_alphas_cumprod.float(), persistent=False)
        widths = [cfg.width * m for m in cfg.width_mult]
        self.time_mlp = nn.Sequential(
            nn.Linear(cfg.time_dim, cfg.cond_dim), nn.SiLU(), nn.Linear(cfg.cond_dim, cfg.cond_dim)
        )
        self.style_embedding = nn.Embedding(cfg.n_styles + 1, cfg.cond_dim)
        self.content_embedding = nn.Embedding(cfg.n_contents + 1, cfg.cond_dim)

        self.stem = nn.Conv1d(cfg.n_channels, widths[0], 3, padding=1)
        self.down, self.downsample = nn.ModuleList(), nn.ModuleList()
        c_prev = widths[0]
        for level, w in enumerate(widths):
            self.down.append(Stage(c_prev, w, cfg.blocks_per_level, level in cfg.attention_levels, cfg))
            last = level == len(widths) - 1
            self.downsample.append(nn.Identity() if last else nn.Conv1d(w, w, 3, stride=2, padding=1))
            c_prev = w
        self.middle = nn.ModuleList(
            ResBlock(c_prev, c_prev, cfg.cond_dim, cfg.norm_groups, cfg.dropout) for _ in range(2)
        )
        self.middle_attention = (
            SelfAttention(c_prev, cfg.n_heads, cfg.norm_groups) if cfg.mid_attention else nn.Identity()
        )
        self.up = nn.ModuleList()
        for level in reversed(range(len(widths))):
            w = widths[level]
            self.up.append(Stage(c_prev + w, w, cfg.blocks_per_level, level in cfg.attention_levels, cfg))
            c_prev = w
        self.out_norm = _group_norm(widths[0], cfg.norm_groups)
        self.prediction_head = _zero(nn.Conv1d(widths[0], cfg.n_channels, 3, padding=1))
        # Denoising C = 104 independent channels is full-rank work that a 32-wide trunk cannot
        # carry. A per-channel temporal filter on the input, its taps set by the step and labels,
        # does the linear part (decision D6); the trunk adds the structured correction.
        if cfg.skip_kernel:
            self.input_filter = _zero(nn.Linear(cfg.cond_dim, cfg.n_channels * cfg.skip_kernel))
        if cfg.multitask:
            root_outputs = N_ROOT * (2 if cfg.root_velocity else 1)
            self.root_head = _head(widths[0], cfg.head_width, root_outputs)
            self.contact_head = _head(widths[0], cfg.head_width, N_CONTACT)

    def preconditioning(self, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """EDM's ``(c_skip, c_out, c_in)`` ``[B, 1, 1]`` at timesteps ``t [B]`` of the VP chain.

        With ``x_t = a x_0 + b eps`` the EDM noise level is ``sigma = b / a`` on ``x_t / a``; in
        terms of ``x_t`` and ``s = sigma_data``: ``c_in = 1 / sqrt(b^2 + a^2 s^2)``,
        ``c_skip = a s^2 c_in^2``, ``c_out = b s c_in``. With ``s = 1`` they are ``(a, b, 1)``: the
        estimate is ``a x_t + b F``, the v-parameterisation with ``F = -v``.
        """
        a, b, s = self.signal[t].reshape(-1, 1, 1), self.noise[t].reshape(-1, 1, 1), self.cfg.sigma_data
        c_in = (b**2 + a**2 * s**2).rsqrt()
        return a * s**2 * c_in**2, b * s * c_in, c_in

    def loss_weight(self, t: Tensor) -> Tensor | None:
        """Per-clip weight ``[B, 1, 1]`` of the squared x0 error that makes Eq. 4 a loss on ``F``:
        ``1 / c_out^2`` when preconditioned (EDM's lambda), None (uniform) otherwise."""
        if self.cfg.preconditioning == "none":
            return None
        return self.preconditioning(t)[1].pow(-2)

    def condition(self, t: Tensor, style: Tensor | None, content: Tensor | None) -> Tensor:
        """The FiLM conditioning vector ``[B, cond_dim]`` from step and labels (None = null label)."""
        B = t.shape[0]
        style = _labels(style, B, self.cfg.n_styles, "style", t.device)
        content = _labels(content, B, self.cfg.n_contents, "content", t.device)
        time = self.time_mlp(timestep_embedding(t, self.cfg.time_dim))
        return F.silu(time + self.style_embedding(style) + self.content_embedding(content))

    def forward(
        self, x_t: Tensor, t: Tensor, style: Tensor | None = None, content: Tensor | None = None
    ) -> dict[str, Tensor]:
        _check_clip(x_t, self.cfg.n_channels, "x_t")
        B, _, T = x_t.shape
        t = torch.as_tensor(t, device=x_t.device)
        if t.ndim == 0:
            t = t.expand(B)
        if t.shape != (B,):
            raise SmlibError(f"t has shape {tuple(t.shape)}; expected [{B}] (one step per clip)")
        cond = self.condition(t, style, content)
        if self.cfg.preconditioning != "none":
            c_skip, c_out, c_in = self.preconditioning(t)
            x_in = c_in * x_t
        else:
            x_in = x_t

        pad = -T % self.cfg.time_multiple
        x_padded = F.pad(x_in, (0, pad), mode="replicate") if pad else x_in
        h = self.stem(x_padded)
        skips = []
        for stage, downsample in zip(self.down, self.downsample):
            h = stage(h, cond)
            skips.append(h)
            h = downsample(h)
        h = self.middle[1](self.middle_attention(self.middle[0](h, cond)), cond)
        for stage in self.up:
            skip = skips.pop()
            if h.shape[-1] != skip.shape[-1]:
                h = F.interpolate(h, scale_factor=2.0, mode="nearest")
            h = stage(torch.cat([h, skip], dim=1), cond)
        h = F.silu(self.out_norm(h))

        main = self.prediction_head(h)[..., :T]
        if self.cfg.skip_kernel:
            main = main + self.filter_input(x_in, cond)
        if self.cfg.preconditioning != "none":
            main = c_skip * x_t + c_out * main
        out = {self.prediction: main}
        if self.cfg.multitask:
            root = self.root_head(h)
            out["root"] = root[:, :N_ROOT, :T]
            out["contacts"] = self.contact_head(h)[..., :T]
            if self.cfg.root_velocity:  # frame t holds the step from t - 1 to t
                out["root_velocity"] = root[:, N_ROOT:, 1:T]
        return out

    def filter_input(self, x: Tensor, cond: Tensor) -> Tensor:
        """The skip path: each channel of ``x [B, C, T]`` filtered in time by its own taps from ``cond``.

        ``y[b, c, t] = sum_j taps[b, c, j] x[b, c, t + j - k // 2]`` (edges replicated): a
        depthwise convolution whose weights differ per clip, computed as one grouped conv1d
        over the ``B * C`` channels (3x faster than unfolding the frames, measured).
        """
        k = self.cfg.skip_kernel
        B, C, T = x.shape
        taps = self.input_filter(cond).view(B * C, 1, k)
        if k == 1:
            return taps.view(B, C, 1) * x
        padded = F.pad(x, (k // 2, k // 2), mode="replicate").reshape(1, B * C, T + k - 1)
        return F.conv1d(padded, taps, groups=B * C).view(B, C, T)


class Discriminator(nn.Module):
    """Conditional 1-D PatchGAN: is (rotations, root, contacts) one natural clip? (Eq. 11)

    ``forward(x0 [B, C, T], root [B, 4, T], contacts [B, 4, T], style [B], content [B])``
    returns per-patch scores ``[B, T / 2**disc_layers]`` (LSGAN: 1 = real, 0 = fake).

    Inputs are on the data's normalised scale: ``x0`` and ``root`` are z-scores (real clips
    stay within about +-7), so the trainer must clamp the estimate x0-hat (e.g. to +-5) before
    it gets here; early in the chain Eq. 8 divides by sqrt(alpha_bar_t) ~ 0.006 and would hand
    the discriminator values in the hundreds (B14). ``contacts`` are probabilities in [0, 1]:
    0/1 labels for real clips, ``sigmoid(logits)`` for generated ones. With
    ``multitask=False`` only ``x0`` is judged (root and contacts are ignored).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        w = cfg.disc_width
        c_in = cfg.n_channels + (N_ROOT + N_CONTACT if cfg.multitask else 0)
        self.stem = nn.Conv1d(c_in, w, 3, padding=1)
        self.style_bias = nn.Embedding(cfg.n_styles + 1, w)
        self.content_bias = nn.Embedding(cfg.n_contents + 1, w)
        nn.init.normal_(self.style_bias.weight, std=0.1)
        nn.init.normal_(self.content_bias.weight, std=0.1)
        layers: list[nn.Module] = []
        for i in range(cfg.disc_layers):
            c_out = w * 2 ** (i + 1)
            layers += [nn.Conv1d(c_out // 2, c_out, 4, stride=2, padding=1),
                       _group_norm(c_out, cfg.norm_groups), nn.LeakyReLU(0.2)]
        self.body = nn.Sequential(*layers)
        self.score = nn.Conv1d(w * 2**cfg.disc_layers, 1, 3, padding=1)

    def forward(self, x0: Tensor, root: Tensor | None = None, contacts: Tensor | None = None,
                style: Tensor | None = None, content: Tensor | None = None) -> Tensor:
        _check_clip(x0, self.cfg.n_channels, "x0")
        B, _, T = x0.shape
        if T < 2**self.cfg.disc_layers:
            raise SmlibError(f"x0 has {T} frames; the discriminator needs >= {2**self.cfg.disc_layers}")
        parts = [x0]
        if self.cfg.multitask:
            if root is None or contacts is None:
                raise SmlibError("a multitask Discriminator needs root [B,4,T] and contacts [B,4,T]")
            for name, part in (("root", root), ("contacts", contacts)):
                if part.shape != (B, 4, T):
                    raise SmlibError(f"{name} has shape {tuple(part.shape)}; expected [{B}, 4, {T}]")
            parts += [root, contacts]
        style = _labels(style, B, self.cfg.n_styles, "style", x0.device)
        content = _labels(content, B, self.cfg.n_contents, "content", x0.device)
        h = self.stem(torch.cat(parts, dim=1))
        h = F.leaky_relu(h + (self.style_bias(style) + self.content_bias(content))[:, :, None], 0.2)
        return self.score(self.body(h)).squeeze(1)


def _labels(labels: Tensor | None, batch: int, n: int, name: str, device: torch.device) -> Tensor:
    """Labels ``[B]`` in 0..n (n = null); None gives the null label for every clip."""
    if labels is None:
        return torch.full((batch,), n, dtype=torch.long, device=device)
    labels = torch.as_tensor(labels, device=device)
    if labels.ndim == 0:
        labels = labels.expand(batch)
    if labels.shape != (batch,) or labels.is_floating_point():
        raise SmlibError(
            f"{name} labels: shape {tuple(labels.shape)} dtype {labels.dtype}; expected [{batch}] integers"
        )
    if labels.numel() and _host_checks(labels) and (int(labels.min()) < 0 or int(labels.max()) > n):
        raise SmlibError(f"{name} labels must be in 0..{n} ({n} = null label); got {labels.tolist()}")
    return labels.long()


def _check_clip(x: Tensor, channels: int, name: str) -> None:
    if x.ndim != 3 or x.shape[1] != channels or x.shape[2] < 1:
        raise SmlibError(f"{name} has shape {tuple(x.shape)}; expected [B, {channels}, T] (channels first)")


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def model_summary(module: nn.Module, depth: int = 2) -> str:
    """A table of sub-modules up to ``depth`` levels deep with their parameter counts."""
    rows = [("module", "type", "parameters")]
    for name, child in module.named_modules():
        level = name.count(".") + 1 if name else 0
        if 0 < level <= depth:
            indented = "  " * (level - 1) + name.split(".")[-1]
            rows.append((indented, type(child).__name__, f"{count_parameters(child):,}"))
    rows.append(("total", type(module).__name__, f"{count_parameters(module):,}"))
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    return "\n".join(f"{a:<{widths[0]}}  {b:<{widths[1]}}  {c:>{widths[2]}}" for a, b, c in rows)
