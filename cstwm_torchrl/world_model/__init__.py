"""The world model (the paper's Figure 2b): state S = [H, Z, x] to the next state, by diffusion.

- :mod:`~cstwm_torchrl.world_model.codec`: :class:`LatentCodec`, the VAE between frames and latents Z.
- :mod:`~cstwm_torchrl.world_model.transition`: :class:`CausalTransition`, the masked E/R/O transition;
  every variant (no mask, single branch, adapted NWM, ...) is a :class:`TransitionConfig`.
- :mod:`~cstwm_torchrl.world_model.diffusion`: :class:`DiffusionTransition`, DDPM training and DDIM imagination.
- :mod:`~cstwm_torchrl.world_model.latent_head`: :class:`LatentEvidenceHead`, H from a latent alone, and
  :class:`LatentClearanceHead`, the robot's clearance and the target's box offset from a latent.
"""

from cstwm_torchrl.world_model.codec import CodecConfig, LatentCodec
from cstwm_torchrl.world_model.diffusion import DiffusionTransition
from cstwm_torchrl.world_model.latent_head import LatentClearanceHead, LatentEvidenceHead, LatentHeadConfig
from cstwm_torchrl.world_model.transition import (VARIANTS, CausalTransition, TransitionConfig, load_transition,
                                                  save_transition)

__all__ = ["VARIANTS", "CausalTransition", "CodecConfig", "LatentCodec", "LatentClearanceHead", "LatentEvidenceHead",
           "LatentHeadConfig",
           "TransitionConfig", "DiffusionTransition", "load_transition", "save_transition"]
