"""smlib: styled motion synthesis and style transfer with denoising diffusion.

A teaching rebuild of Chang, Findlay, Zhang and Shum, "Unifying Human Motion Synthesis and
Style Transfer with Denoising Diffusion Probabilistic Models" (GRAPP 2023).

Modules (one concept each): ``rotations``, ``bvh``, ``kinematics``, ``skeleton``, ``features``,
``data``, ``diffusion``, ``models``, ``losses``, ``train``, ``evaluate``, ``postprocess``,
``plotting``, ``viewer``, ``sampling``, ``ablation``, ``course``; ``config`` holds presets and
fast mode.
"""

__version__ = "0.1.0"
