"""The CST-WM transition and its variants, as configurations of one model (paper Sec. 3.2, App. A, App. D).

One pass of the transition predicts the denoiser output for the noisy next latent
Z~_u given the state S_l = [H_l, Z_l, x_l] and the action a_l. Token groups (DESIGN.md
section 5; B = batch, D = hidden, N = latent patches per frame):

======  ==============  =========================================================
group   shape           built from
======  ==============  =========================================================
``E``   [B, n_E, D]     target evidence: learned tokens + W_h h_l, with the scalar
                        h_l = 0.4 H_vis + 0.6 sqrt(H_area)
``P``   [B, 1, D]       current pose x_l
``C``   [B, F*N, D]     patches of the clean context latent(s) Z_l (static: no layer
                        updates them)
``Rx``  [B, 1, D]       next pose x_{l+1} = f_x(x_l, a_l) (exact kinematics)
``Ra``  [B, 1, D]       the action embedding W_a(a_l)
``O``   [B, 1 + N, D]   a diffusion-time token + patches of the noisy next latent
======  ==============  =========================================================

Each layer updates the groups in ``order`` (default E, then R's pose sub-layer Rx,
then R's action sub-layer Ra, then O), each with its own pre-LN attention + FFN block
(queries: the group; keys and values: the groups it may read). Who reads whom, in the
full model: E reads E, P, C; Rx and Ra read Rx, Ra, P; O reads O, C, E, Rx, Ra, P. The
diffusion time enters only through O's time token and the action only through Ra, so
dE/da = 0 and dE/dO = 0 by construction, and E, P, C, R (and the keys and values that
O's blocks read from them) are computed once per imagined step and reused by every
denoising pass (:meth:`CausalTransition.context` and :meth:`CausalTransition.denoise`).

Decisions this module makes where the paper and DESIGN.md leave room:

- E has ``evidence_tokens`` (4) tokens, each a learned embedding plus the same linear
  embedding of h_l; P and Rx share one pose embedding (an MLP of x, y, cos yaw, sin yaw);
  the action is divided by its limits before W_a. Patches carry fixed 2-D sin-cos
  positions (no parameters) and every group a learned type embedding.
- The time enters O as one token (U-ViT style) rather than adaLN, which would put it in
  every block; the evidence head reads the mean of O's *patch* tokens.
- Mask depth (App. D, variants B-D): the mask on E holds in the first ``mask_layers``
  layers; in the rest E also reads Rx and Ra (never O, so it stays cacheable and
  time-independent). ``no_mask`` (the paper's w/o masking) is ``mask_layers = 0``;
  B, C, D are 1/4, 1/2 and 3/4 of the layers. A is the single branch.
- Single branch (w/o factorization, mask depth A): one block per layer whose queries
  are E, Rx, Ra and O together and whose keys are every group: a quarter of the
  factorized model's blocks at the same depth and width.
- Shuffled order: O, Ra, Rx, E (O then reads E and R of the previous layer).
- Deterministic: one pass; O's patches are the context latent instead of noise, the
  time is fixed at 0 and the output is the next latent (trained by regression).
- TrackVLA-style: the single branch with the action (and time) in every block through
  adaLN, as a non-factorized predictor conditioned on the action everywhere.
- Adapted NWM (``architecture="cdit"``): CDiT blocks as NWM's: adaLN from time + action
  (11 modulation vectors: self-attention, cross-attention to the context for both its
  queries and the context, FFN), self-attention over the next-frame tokens,
  cross-attention to the context frames. No E branch.

Attention is ``torch.nn.functional.scaled_dot_product_attention``; the FLOP counts of
:func:`model_card` count the linear layers (PyTorch's counter does not count SDPA on the
CPU), the convention of the paper's figures.

Example:
    >>> config = TransitionConfig.preset("cpu")
    >>> model = CausalTransition(config)
    >>> b = 2
    >>> out = model(torch.randn(b, 4, 16, 16), torch.tensor([10, 500]), torch.randn(b, 4, 16, 16),
    ...             torch.rand(b), torch.zeros(b, 3), torch.zeros(b, 3))
    >>> out.prediction.shape, out.evidence.shape
    (torch.Size([2, 4, 16, 16]), torch.Size([2, 2]))
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from cstwm_envs.robot import RobotConfig, integrate_pose
from cstwm_torchrl.checkpoint import SHIPPED_CHECKPOINTS, load_state, read_checkpoint, save_checkpoint

SHIPPED_WORLD_MODEL = SHIPPED_CHECKPOINTS / "cstwm_cpu"  # the cpu preset's full model (`make world-model`)

GROUPS = ("E", "P", "C", "Rx", "Ra", "O")
UPDATED = ("E", "Rx", "Ra", "O")
FULL_READS = {"E": ("E", "P", "C"), "Rx": ("Rx", "Ra", "P"), "Ra": ("Rx", "Ra", "P"), "O": ("O", "C", "E", "Rx", "Ra", "P")}
VARIANTS = ("full", "no_mask", "mask_shallow", "mask_partial", "mask_deeper", "single_branch", "shuffled",
            "deterministic", "no_distance_loss", "nwm", "trackvla")
PREDICTION_TYPES = ("epsilon", "v_prediction", "sample")
TIMESTEP_SPACINGS = ("leading", "trailing")  # the DDIM sampler's placements of S steps (diffusers' names)


@dataclass
class TransitionConfig:
    """Sizes and variant of the transition; validated on construction.

    Args:
        latent_channels, latent_size: Z is [latent_channels, latent_size, latent_size].
        patch_size: side of a latent patch (one token per patch).
        context_frames: clean context latents F (1: the current step only, as the paper).
        hidden, depth, heads, ffn: transformer width, layers, attention heads, FFN width.
        evidence_tokens: n_E.
        architecture: ``"causal"`` (token groups) or ``"cdit"`` (the adapted NWM).
        factorized: False gives the single branch.
        mask_layers: layers (from the first) in which E may not read R; None = all.
        order: the update order of the groups in a layer.
        action_adaln: the action (and time) modulate every block through adaLN (TrackVLA-style).
        deterministic: one-pass regression of the next latent.
        prediction_type: the diffusion target (diffusers' names); ``sample`` when deterministic.
        timestep_spacing: where the DDIM sampler puts its S steps among the 1000 training steps (diffusers'
            ``timestep_spacing``): ``leading`` (diffusers' default, S = 3 samples at 666, 333, 0; every
            checkpoint before the setting was kept) or ``trailing`` (999, 666, 332: the first pass starts at
            the pure noise it is given, as a distilled student needs).
        distilled_steps: a student distilled from a DDIM teacher to sample in this many passes (Luhman &
            Luhman 2021: it maps the noise to the teacher's sample; ``prediction_type="sample"``,
            ``timestep_spacing="trailing"``); it samples with exactly that many. None: a diffusion model,
            any S.
        distance_loss_weight, evidence_loss_weight: loss weights (training; 0.2 and 1.0 in the paper).
        variant: the name this configuration was made as (informative).
    """

    latent_channels: int = 4
    latent_size: int = 16
    patch_size: int = 2
    context_frames: int = 1
    hidden: int = 128
    depth: int = 4
    heads: int = 4
    ffn: int = 512
    evidence_tokens: int = 4
    architecture: str = "causal"
    factorized: bool = True
    mask_layers: int | None = None
    order: tuple[str, ...] = ("E", "Rx", "Ra", "O")
    action_adaln: bool = False
    deterministic: bool = False
    prediction_type: str = "v_prediction"
    timestep_spacing: str = "leading"
    distilled_steps: int | None = None
    distance_loss_weight: float = 0.2
    evidence_loss_weight: float = 1.0
    variant: str = "full"

    def __post_init__(self):
        self.order = tuple(self.order)
        for name in ("latent_channels", "latent_size", "patch_size", "context_frames", "hidden", "depth", "heads",
                     "ffn", "evidence_tokens"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.latent_size % self.patch_size:
            raise ValueError(f"patch_size {self.patch_size} must divide latent_size {self.latent_size}")
        if self.hidden % self.heads:
            raise ValueError(f"heads {self.heads} must divide hidden {self.hidden}")
        if self.architecture not in ("causal", "cdit"):
            raise ValueError(f"architecture must be 'causal' or 'cdit', got {self.architecture!r}")
        if sorted(self.order) != sorted(UPDATED):
            raise ValueError(f"order must be a permutation of {UPDATED}, got {self.order}")
        if self.mask_layers is not None and not 0 <= self.mask_layers <= self.depth:
            raise ValueError(f"mask_layers must be in [0, depth={self.depth}] or None, got {self.mask_layers}")
        if self.prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, got {self.prediction_type!r}")
        if self.deterministic and self.prediction_type != "sample":
            raise ValueError("a deterministic transition predicts the next latent: prediction_type must be 'sample'")
        if self.timestep_spacing not in TIMESTEP_SPACINGS:
            raise ValueError(f"timestep_spacing must be one of {TIMESTEP_SPACINGS}, got {self.timestep_spacing!r}")
        if self.distilled_steps is not None:
            if isinstance(self.distilled_steps, bool) or not isinstance(self.distilled_steps, int) \
                    or self.distilled_steps < 1:
                raise ValueError(f"distilled_steps must be an integer >= 1 or None, got {self.distilled_steps!r}")
            if self.deterministic or self.prediction_type != "sample" or self.timestep_spacing != "trailing":
                raise ValueError("a distilled student predicts the teacher's sample from pure noise: it needs "
                                 "deterministic=False, prediction_type='sample' and timestep_spacing='trailing'")
        if self.action_adaln and self.factorized:
            raise ValueError("action_adaln (action in every block) is the non-factorized TrackVLA-style predictor: "
                             "set factorized=False")

    def student(self) -> "TransitionConfig":
        """This config made a one-pass student of a model of this config (``distilled_steps=1``; its sizes and
        variant are kept: ``recipes/train_world_model.py --distill-from``)."""
        return replace(self, prediction_type="sample", timestep_spacing="trailing", distilled_steps=1)

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        """(C, h, w) of Z."""
        return (self.latent_channels, self.latent_size, self.latent_size)

    @property
    def patches(self) -> int:
        """N, patches per latent frame."""
        return (self.latent_size // self.patch_size) ** 2

    @property
    def has_evidence_branch(self) -> bool:
        return self.architecture == "causal"

    def reads(self, layer: int) -> dict[str, tuple[str, ...]]:
        """Who reads whom in ``layer`` (factorized causal transitions): query group -> key groups."""
        reads = dict(FULL_READS)
        masked = self.depth if self.mask_layers is None else self.mask_layers
        if layer >= masked:
            reads["E"] = ("E", "P", "C", "Rx", "Ra")
        return reads

    @property
    def cacheable(self) -> bool:
        """Whether E, P, C, R do not depend on O or on the diffusion time (then they are computed once per step)."""
        return self.architecture == "causal" and self.factorized and not self.action_adaln

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "TransitionConfig":
        unknown = set(values) - {f.name for f in cls.__dataclass_fields__.values()}
        if unknown:
            raise ValueError(f"unknown transition config fields {sorted(unknown)}")
        return cls(**values)

    @classmethod
    def preset(cls, name: str, variant: str = "full") -> "TransitionConfig":
        """A preset (``cpu``: 64 px views, 4x16x16 latents; ``paper``: 224 px, 4x28x28, patch 1, 12 layers,
        hidden 512, 8 heads, FFN 2048) made into a variant (see :data:`VARIANTS`).

        The ``cpu`` sizes (hidden 128, 4 layers, 4 heads, FFN 512, patch 2: 64 patch tokens per
        frame) are chosen so that training on 2 CPU cores gets far in well under an hour;
        ``v_prediction`` because epsilon prediction sampled off-manifold latents at this scale
        and training time (``NOTES-worldmodel.md``); the paper preset keeps epsilon.
        The ``nwm`` variant at the ``paper`` preset is NWM's CDiT-XL/2 (depth 28, hidden 1152, 16
        heads, patch 2, 4 context frames: the paper's calibration point).
        """
        if name == "cpu":
            base = cls()
        elif name == "paper":
            base = cls(latent_size=28, patch_size=1, hidden=512, depth=12, heads=8, ffn=2048,
                       prediction_type="epsilon")
        else:
            raise ValueError(f"preset must be 'cpu' or 'paper', got {name!r}")
        return base.variant_of(variant, paper=name == "paper")

    def variant_of(self, variant: str, paper: bool = False) -> "TransitionConfig":
        """This configuration made into ``variant`` (one of :data:`VARIANTS`)."""
        d = self.depth
        changes = {
            "full": {},
            "no_mask": {"mask_layers": 0},
            "mask_shallow": {"mask_layers": d // 4},
            "mask_partial": {"mask_layers": d // 2},
            "mask_deeper": {"mask_layers": (3 * d) // 4},
            "single_branch": {"factorized": False},
            "shuffled": {"order": ("O", "Ra", "Rx", "E")},
            "deterministic": {"deterministic": True, "prediction_type": "sample"},
            "no_distance_loss": {"distance_loss_weight": 0.0},
            "nwm": {"architecture": "cdit", "distance_loss_weight": 0.0},
            "trackvla": {"factorized": False, "action_adaln": True},
        }
        if variant not in changes:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        change = dict(changes[variant])
        if variant == "nwm" and paper:
            change.update(depth=28, hidden=1152, heads=16, ffn=4 * 1152, patch_size=2, context_frames=4)
        return replace(self, variant=variant, **change)


class TransitionOutput(NamedTuple):
    """What one pass returns.

    prediction: [B, C, h, w] the denoiser output (``prediction_type``; the next latent if deterministic).
    evidence: [B, 2] the head's reading [H_vis, sqrt(H_area)] in [0, 1] (g_psi on the mean O patch token).
    distance_logit: [B] g_dist on E (in-range next distance; None without an E branch).
    evidence_tokens: [B, n_E, D] final-layer E (None without an E branch).
    head_input: [B, D] the mean final-layer O patch token that g_psi reads.
    """

    prediction: torch.Tensor
    evidence: torch.Tensor
    distance_logit: torch.Tensor | None
    evidence_tokens: torch.Tensor | None
    head_input: torch.Tensor


class StepContext(NamedTuple):
    """What a sampling call reuses in every denoising pass of one imagined step (cacheable variants).

    keys_values: per layer, the keys and values [B, heads, M, D/heads] that O's block reads from E, P, C, R.
    evidence_tokens: [B, n_E, D] final-layer E; distance_logit: [B].
    """

    keys_values: list[tuple[torch.Tensor, torch.Tensor]]
    evidence_tokens: torch.Tensor
    distance_logit: torch.Tensor


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN: x * (1 + scale) + shift, with [B, D] shift and scale over [B, T, D] tokens."""
    return x * (1 + scale[:, None]) + shift[:, None]


class Attention(nn.Module):
    """Multi-head attention with separate query and key/value inputs (SDPA)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.query = nn.Linear(dim, dim)
        self.key_value = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def split(self, x: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape
        return x.view(b, t, self.heads, d // self.heads).transpose(1, 2)

    def project_keys(self, keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(k, v) [B, heads, M, D/heads] of key tokens [B, M, D] (already normalised)."""
        k, v = self.key_value(keys).chunk(2, dim=-1)
        return self.split(k), self.split(v)

    def forward(self, queries: torch.Tensor, keys: torch.Tensor | None,
                extra: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        k, v = self.project_keys(keys) if keys is not None else extra
        if keys is not None and extra is not None:
            k, v = torch.cat([k, extra[0]], dim=2), torch.cat([v, extra[1]], dim=2)
        out = F.scaled_dot_product_attention(self.split(self.query(queries)), k, v)
        b, _, t, _ = out.shape
        return self.out(out.transpose(1, 2).reshape(b, t, -1))


class TanhGELU(nn.Module):
    """GELU with the tanh approximation, 0.5 x (1 + tanh(u)) with u = sqrt(2/pi) (x + 0.044715 x^3).

    Under ``torch.compile`` it is written as the same function, x sigmoid(2u), because inductor's CPU
    kernels vectorize exp well and tanh poorly (docs/planning.md, precision and compilation). Eager calls
    ATen's fused kernel, ``F.gelu(x, approximate="tanh")``.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.compiler.is_compiling():
            return x * torch.sigmoid(2 * 0.7978845608028654 * (x + 0.044715 * x * x * x))
        return F.gelu(x, approximate="tanh")


class FeedForward(nn.Sequential):
    def __init__(self, dim: int, hidden: int):
        super().__init__(nn.Linear(dim, hidden), TanhGELU(), nn.Linear(hidden, dim))


class Block(nn.Module):
    """Pre-LN attention (queries read keys) + FFN; with ``adaln``, both modulated by a condition [B, D]."""

    def __init__(self, dim: int, heads: int, ffn: int, adaln: bool = False):
        super().__init__()
        self.norm_attention = nn.LayerNorm(dim, elementwise_affine=not adaln, eps=1e-6)
        self.attention = Attention(dim, heads)
        self.norm_ffn = nn.LayerNorm(dim, elementwise_affine=not adaln, eps=1e-6)
        self.ffn = FeedForward(dim, ffn)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim)) if adaln else None

    def forward(self, x: torch.Tensor, keys: torch.Tensor | None, condition: torch.Tensor | None = None,
                cached: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        if self.modulation is None:
            q = self.norm_attention(x)
            k = self.norm_attention(keys) if keys is not None else None
            x = x + self.attention(q, k, cached)
            return x + self.ffn(self.norm_ffn(x))
        shift_a, scale_a, gate_a, shift_f, scale_f, gate_f = self.modulation(condition).chunk(6, dim=-1)
        q = modulate(self.norm_attention(x), shift_a, scale_a)
        k = modulate(self.norm_attention(keys), shift_a, scale_a)
        x = x + gate_a[:, None] * self.attention(q, k)
        return x + gate_f[:, None] * self.ffn(modulate(self.norm_ffn(x), shift_f, scale_f))

    def project_keys(self, keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The keys and values this block reads from ``keys`` [B, M, D] (for the step context)."""
        return self.attention.project_keys(self.norm_attention(keys))


class CDiTBlock(nn.Module):
    """NWM's conditional DiT block: adaLN (11 vectors from time + action), self-attention over the
    next-frame tokens, cross-attention to the (modulated) context tokens, FFN."""

    def __init__(self, dim: int, heads: int, ffn: int):
        super().__init__()
        self.norm_self = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.self_attention = Attention(dim, heads)
        self.norm_query = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.norm_context = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.cross_attention = Attention(dim, heads)
        self.norm_ffn = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.ffn = FeedForward(dim, ffn)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 11 * dim))

    def forward(self, x: torch.Tensor, context: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        (shift_s, scale_s, gate_s, shift_c, scale_c, shift_q, scale_q, gate_q, shift_f, scale_f,
         gate_f) = self.modulation(condition).chunk(11, dim=-1)
        h = modulate(self.norm_self(x), shift_s, scale_s)
        x = x + gate_s[:, None] * self.self_attention(h, h)
        c = modulate(self.norm_context(context), shift_c, scale_c)
        x = x + gate_q[:, None] * self.cross_attention(modulate(self.norm_query(x), shift_q, scale_q), c)
        return x + gate_f[:, None] * self.ffn(modulate(self.norm_ffn(x), shift_f, scale_f))


class EvidenceHead(nn.Sequential):
    """g_psi: LayerNorm, D x D linear, GELU, D x 2 linear, sigmoid -> [H_vis, sqrt(H_area)] (0.26M at D = 512)."""

    def __init__(self, dim: int):
        super().__init__(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, 2), nn.Sigmoid())


class CausalTransition(nn.Module):
    """The transition T_theta of CST-WM and of every variant (see the module docstring).

    Args:
        config: :class:`TransitionConfig`.
        robot: the platform (action limits for W_a's normalisation, dt for f_x).

    Inputs of :meth:`forward` (B = batch):
        noisy: [B, C, h, w] the noisy next latent Z~_u (the context latent when deterministic).
        timestep: [B] diffusion step u in [0, 1000).
        context: [B, C, h, w] (or [B, F, C, h, w]) the clean current latent(s) Z_l.
        evidence: [B] the scalar h_l = 0.4 H_vis + 0.6 sqrt(H_area) in [0, 1].
        pose: [B, 3] x_l; action: [B, 3] a_l.
    """

    def __init__(self, config: TransitionConfig = TransitionConfig(), robot: RobotConfig = RobotConfig()):
        super().__init__()
        from diffusers.models.embeddings import TimestepEmbedding, Timesteps, get_2d_sincos_pos_embed

        self.config, self.robot = config, robot
        c, d, p = config, config.hidden, config.patch_size
        self.register_buffer("action_scale", torch.tensor(robot.action_high, dtype=torch.float32), persistent=False)
        grid = c.latent_size // p
        self.register_buffer("positions", get_2d_sincos_pos_embed(d, grid, base_size=grid, output_type="pt").float()[None],
                             persistent=False)
        self.patchify = nn.Conv2d(c.latent_channels, d, kernel_size=p, stride=p)
        self.time_frequencies = Timesteps(256, flip_sin_to_cos=True, downscale_freq_shift=0)
        self.time_embedding = TimestepEmbedding(256, d)
        self.action_embedding = nn.Linear(3, d)  # W_a
        self.frame_embedding = nn.Parameter(torch.zeros(c.context_frames, d))
        self.unpatchify = nn.Sequential(nn.LayerNorm(d, elementwise_affine=False, eps=1e-6),
                                        nn.Linear(d, p * p * c.latent_channels))
        self.evidence_head = EvidenceHead(d)
        if c.architecture == "cdit":
            self.blocks = nn.ModuleList(CDiTBlock(d, c.heads, c.ffn) for _ in range(c.depth))
            self.distance_head = None
            return
        self.evidence_queries = nn.Parameter(torch.randn(c.evidence_tokens, d) * 0.02)
        self.evidence_embedding = nn.Linear(1, d)  # W_h
        self.pose_embedding = nn.Sequential(nn.Linear(4, d), nn.SiLU(), nn.Linear(d, d))
        self.group_embedding = nn.ParameterDict({g: nn.Parameter(torch.zeros(d)) for g in GROUPS})
        if c.factorized:
            self.blocks = nn.ModuleList(nn.ModuleDict({g: Block(d, c.heads, c.ffn) for g in UPDATED})
                                        for _ in range(c.depth))
        else:
            self.blocks = nn.ModuleList(nn.ModuleDict({"all": Block(d, c.heads, c.ffn, adaln=c.action_adaln)})
                                        for _ in range(c.depth))
        self.distance_head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, d // 2), nn.GELU(), nn.Linear(d // 2, 1))

    # ------------------------------------------------------------------ inputs
    def _check(self, name: str, x: torch.Tensor, shape: tuple):
        if tuple(x.shape[1:]) != shape:
            raise ValueError(f"{name} must be [B, {', '.join(map(str, shape))}], got {tuple(x.shape)}")

    def _patches(self, latent: torch.Tensor) -> torch.Tensor:
        return self.patchify(latent).flatten(2).transpose(1, 2) + self.positions

    def _context_tokens(self, context: torch.Tensor) -> torch.Tensor:
        c = self.config
        latent = (c.latent_channels, c.latent_size, c.latent_size)
        if context.ndim == 4 and c.context_frames == 1:
            context = context[:, None]
        self._check("context", context, (c.context_frames, *latent))
        b = context.shape[0]
        tokens = self._patches(context.flatten(0, 1)).unflatten(0, (b, c.context_frames))
        return (tokens + self.frame_embedding[None, :, None]).flatten(1, 2)

    def _pose_tokens(self, pose: torch.Tensor) -> torch.Tensor:
        features = torch.stack([pose[:, 0], pose[:, 1], pose[:, 2].cos(), pose[:, 2].sin()], dim=-1)
        return self.pose_embedding(features)[:, None]

    def _time(self, timestep: torch.Tensor, batch: int) -> torch.Tensor:
        timestep = torch.as_tensor(timestep, device=self.positions.device).reshape(-1).expand(batch)
        return self.time_embedding(self.time_frequencies(timestep).to(self.positions.dtype))

    def _state_tokens(self, context, evidence, pose, action) -> dict[str, torch.Tensor]:
        """E, P, C, Rx, Ra tokens of the state and action."""
        self._check("pose", pose, (3,))
        self._check("action", action, (3,))
        if evidence.ndim != 1 or evidence.shape[0] != pose.shape[0]:
            raise ValueError(f"evidence must be [B] = [{pose.shape[0]}] scalars, got {tuple(evidence.shape)}")
        g = self.group_embedding
        e = self.evidence_queries[None] + self.evidence_embedding(evidence[:, None].to(pose.dtype))[:, None]
        next_pose = integrate_pose(pose, action, self.robot.dt)
        return {"E": e + g["E"], "P": self._pose_tokens(pose) + g["P"], "C": self._context_tokens(context) + g["C"],
                "Rx": self._pose_tokens(next_pose) + g["Rx"],
                "Ra": self.action_embedding(action / self.action_scale)[:, None] + g["Ra"]}

    def _observation_tokens(self, noisy, timestep) -> torch.Tensor:
        c = self.config
        self._check("noisy", noisy, (c.latent_channels, c.latent_size, c.latent_size))
        time = self._time(timestep, noisy.shape[0])[:, None]
        return torch.cat([time, self._patches(noisy)], dim=1) + self.group_embedding["O"]

    # ------------------------------------------------------------------ outputs
    def _output(self, patches: torch.Tensor, e: torch.Tensor | None) -> TransitionOutput:
        c, p = self.config, self.config.patch_size
        grid = c.latent_size // p
        x = self.unpatchify(patches)  # [B, N, p*p*C]
        x = x.view(-1, grid, grid, p, p, c.latent_channels).permute(0, 5, 1, 3, 2, 4)
        prediction = x.reshape(-1, c.latent_channels, c.latent_size, c.latent_size)
        head_input = patches.mean(dim=1)
        distance = self.distance_head(e.mean(dim=1)).squeeze(-1) if e is not None else None
        return TransitionOutput(prediction, self.evidence_head(head_input), distance, e, head_input)

    # ------------------------------------------------------------------ passes
    def forward(self, noisy, timestep, context, evidence, pose, action) -> TransitionOutput:
        """One full (uncached) pass; see the class docstring for the inputs."""
        c = self.config
        if c.architecture == "cdit":
            return self._forward_cdit(noisy, timestep, context, action)
        tokens = self._state_tokens(context, evidence, pose, action)
        tokens["O"] = self._observation_tokens(noisy, timestep)
        condition = None
        if c.action_adaln:
            condition = self._time(timestep, noisy.shape[0]) + self.action_embedding(action / self.action_scale)
        for layer, blocks in enumerate(self.blocks):
            if c.factorized:
                reads = c.reads(layer)
                for group in c.order:
                    keys = torch.cat([tokens[k] for k in reads[group]], dim=1)
                    tokens[group] = blocks[group](tokens[group], keys)
            else:  # single branch: every updated group at once, reading every group
                sizes = [tokens[g].shape[1] for g in UPDATED]
                queries = torch.cat([tokens[g] for g in UPDATED], dim=1)
                keys = torch.cat([queries, tokens["P"], tokens["C"]], dim=1)
                for g, x in zip(UPDATED, blocks["all"](queries, keys, condition).split(sizes, dim=1)):
                    tokens[g] = x
        return self._output(tokens["O"][:, 1:], tokens["E"])

    def _forward_cdit(self, noisy, timestep, context, action) -> TransitionOutput:
        c = self.config
        self._check("noisy", noisy, (c.latent_channels, c.latent_size, c.latent_size))
        self._check("action", action, (3,))
        x, ctx = self._patches(noisy), self._context_tokens(context)
        condition = self._time(timestep, noisy.shape[0]) + self.action_embedding(action / self.action_scale)
        for block in self.blocks:
            x = block(x, ctx, condition)
        return self._output(x, None)

    def context(self, context, evidence, pose, action) -> StepContext:
        """E, P, C, R through every layer and the keys/values O's blocks read from them: computed once per
        imagined step (cacheable variants only; the inputs as in :meth:`forward`)."""
        c = self.config
        if not c.cacheable:
            raise ValueError(f"variant {c.variant!r} cannot cache the step context: its E/R tokens depend on O or time")
        tokens = self._state_tokens(context, evidence, pose, action)
        keys_values = []
        for layer, blocks in enumerate(self.blocks):
            reads = c.reads(layer)
            for group in c.order:
                if group == "O":
                    others = torch.cat([tokens[k] for k in reads["O"] if k != "O"], dim=1)
                    keys_values.append(blocks["O"].project_keys(others))
                    continue
                keys = torch.cat([tokens[k] for k in reads[group]], dim=1)
                tokens[group] = blocks[group](tokens[group], keys)
        distance = self.distance_head(tokens["E"].mean(dim=1)).squeeze(-1)
        return StepContext(keys_values, tokens["E"], distance)

    def denoise(self, noisy, timestep, step_context: StepContext) -> TransitionOutput:
        """One denoising pass that reuses ``step_context`` (equal to :meth:`forward` up to float rounding)."""
        o = self._observation_tokens(noisy, timestep)
        for blocks, cached in zip(self.blocks, step_context.keys_values):
            o = blocks["O"](o, o, cached=cached)
        out = self._output(o[:, 1:], None)
        return out._replace(distance_logit=step_context.distance_logit, evidence_tokens=step_context.evidence_tokens)

    def evidence_representation(self, out: TransitionOutput) -> torch.Tensor:
        """The target representation whose action-dependence the structure diagnostics measure: the final E
        tokens [B, n_E*D], or, without an E branch, the head's input [B, D]."""
        if out.evidence_tokens is not None:
            return out.evidence_tokens.flatten(1)
        return out.head_input


def save_transition(model: CausalTransition, path, extra: dict | None = None) -> None:
    """Write ``model.safetensors`` and ``config.json`` (the :class:`TransitionConfig`, the robot and ``extra``)."""
    save_checkpoint(path, model, model.config.to_dict(), extra, robot=model.robot.to_dict())


def load_transition(path, expected: TransitionConfig | None = None, device: str | torch.device = "cpu"
                    ) -> CausalTransition:
    """A transition written by :func:`save_transition` (safetensors: nothing is unpickled).

    Args:
        path: the checkpoint directory.
        expected: if given, the configuration the caller needs; a checkpoint of another configuration or
            variant fails with an error naming the fields that differ.
    """
    meta, state = read_checkpoint(path, "CausalTransition", device)
    config = TransitionConfig.from_dict(meta["config"])
    if expected is not None and config != expected:
        ours, theirs = expected.to_dict(), config.to_dict()
        diff = {k: (theirs[k], ours[k]) for k in ours if ours[k] != theirs[k]}
        raise ValueError(f"{path} holds a transition of another configuration; (checkpoint, expected): {diff}")
    model = CausalTransition(config, RobotConfig(**meta["robot"]))
    load_state(model, state, path)
    return model.to(device).eval()


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def random_inputs(config: TransitionConfig, batch: int = 1, seed: int = 0) -> dict[str, torch.Tensor]:
    """A random input batch of :meth:`CausalTransition.forward` (for counting and checks)."""
    g = torch.Generator().manual_seed(seed)
    latent = (config.latent_channels, config.latent_size, config.latent_size)
    context = torch.randn(batch, config.context_frames, *latent, generator=g)
    return {"noisy": torch.randn(batch, *latent, generator=g), "timestep": torch.randint(0, 1000, (batch,), generator=g),
            "context": context[:, 0] if config.context_frames == 1 else context,
            "evidence": torch.rand(batch, generator=g), "pose": torch.randn(batch, 3, generator=g),
            "action": (torch.rand(batch, 3, generator=g) * 2 - 1) * torch.tensor(RobotConfig().action_high)}


def flops_per_pass(model: CausalTransition, cached: bool = False) -> int:
    """FLOPs of one denoising pass for one sample (``torch.utils.flop_counter``: linear layers and
    convolutions; SDPA is not counted on the CPU). With ``cached``, the pass that reuses the step context."""
    from torch.utils.flop_counter import FlopCounterMode

    inputs = random_inputs(model.config)
    with torch.no_grad():
        step = model.context(inputs["context"], inputs["evidence"], inputs["pose"], inputs["action"]) if cached else None
        with FlopCounterMode(display=False) as counter:
            if cached:
                model.denoise(inputs["noisy"], inputs["timestep"], step)
            else:
                model(**inputs)
    return counter.get_total_flops()


def structure_jacobians(model: CausalTransition, directions: int = 4, seed: int = 0) -> dict[str, float]:
    """max |dE/da| (exact: the Jacobian's three columns) and max |dE/dO . v| over ``directions`` random unit
    directions v of the noisy-latent input (zero for all v iff the Jacobian is zero, with probability one),
    by forward-mode autograd on a random input of one sample. SDPA runs its math backend here, which
    supports forward-mode AD (the CPU flash kernel does not)."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    inputs = random_inputs(model.config, seed=seed)

    def representation(**changed):
        return model.evidence_representation(model(**{**inputs, **changed}))

    g = torch.Generator().manual_seed(seed + 1)
    with sdpa_kernel(SDPBackend.MATH), torch.no_grad():
        da = max(torch.func.jvp(lambda a: representation(action=a), (inputs["action"],),
                                (torch.eye(3)[i][None],))[1].abs().max().item() for i in range(3))
        do = 0.0
        for _ in range(directions):
            v = torch.randn(inputs["noisy"].shape, generator=g)
            do = max(do, torch.func.jvp(lambda o: representation(noisy=o), (inputs["noisy"],),
                                        (v / v.norm(),))[1].abs().max().item())
    return {"max_abs_dE_da": da, "max_abs_dE_dO_directional": do}


def with_config(transition: CausalTransition, config: TransitionConfig) -> CausalTransition:
    """``transition``'s weights under ``config`` (eval mode): how it samples or reads may differ, not its shapes;
    a config that changes a weight's shape raises ``ValueError``."""
    derived = CausalTransition(config).eval()
    try:
        derived.load_state_dict(transition.state_dict())
    except RuntimeError as error:
        raise ValueError(f"the config changes the weights' shapes: only how the model samples or reads may "
                         f"differ ({error})") from None
    return derived


def model_card(config: TransitionConfig, jacobians: bool = True) -> dict:
    """The figures of a configuration: parameters (total, evidence head), GFLOPs per sample per pass (full and,
    for cacheable variants, with the step context reused) and the structure Jacobians."""
    torch.manual_seed(0)
    model = CausalTransition(config).eval()
    card = {"variant": config.variant, "config": config.to_dict(),
            "parameters": count_parameters(model), "evidence_head_parameters": count_parameters(model.evidence_head),
            "gflops_per_pass": flops_per_pass(model) / 1e9,
            "gflops_per_cached_pass": flops_per_pass(model, cached=True) / 1e9 if config.cacheable else None,
            "cacheable": config.cacheable, "evidence_branch": config.has_evidence_branch}
    if jacobians:
        card.update(structure_jacobians(model))
        if not config.has_evidence_branch:
            card["jacobian_note"] = "no E branch: the Jacobians are of the evidence head's input (mean final O tokens)"
    return card


def format_card(card: dict) -> str:
    """The card as aligned text."""
    lines = [f"variant              {card['variant']}",
             f"parameters           {card['parameters'] / 1e6:.2f}M",
             f"evidence head        {card['evidence_head_parameters'] / 1e6:.3f}M",
             f"GFLOPs per pass      {card['gflops_per_pass']:.3g} (one sample)"]
    if card["gflops_per_cached_pass"] is not None:
        lines.append(f"  with step context  {card['gflops_per_cached_pass']:.3g} (E, P, C, R computed once per step)")
    if "max_abs_dE_da" in card:
        lines.append(f"max |dE/da|          {card['max_abs_dE_da']:.3g}")
        lines.append(f"max |dE/dO . v|      {card['max_abs_dE_dO_directional']:.3g}")
    if "jacobian_note" in card:
        lines.append(f"note                 {card['jacobian_note']}")
    return "\n".join(lines)


__all__ = ["CausalTransition", "StepContext", "TransitionConfig", "TransitionOutput", "VARIANTS", "model_card",
           "format_card", "flops_per_pass", "structure_jacobians", "count_parameters", "random_inputs",
           "save_transition", "load_transition", "with_config"]
