"""smlib: styled motion synthesis and style transfer with denoising diffusion.

A teaching rebuild of Chang, Findlay, Zhang and Shum, "Unifying Human Motion Synthesis and
Style Transfer with Denoising Diffusion Probabilistic Models" (GRAPP 2023).

A flat package, one concept per module, in the order the course meets them:

- data: ``rotations``, ``bvh``, ``kinematics``, ``skeleton``, ``layout`` (the 132 channels),
  ``features``, ``clips`` (any BVH clip on the CMU topology, brought to the training skeleton), ``xia`` (names, labels, splits), ``windows``, ``normalize``, ``data``, ``download``;
- the method: ``diffusion``, ``toy``, ``models``, ``losses``, ``recipe`` (TrainConfig and its
  presets), ``train``, ``runs`` (checkpoints, ``load_run``, the pretrained model);
- using it: ``sampling``, ``editing``, ``postprocess``, ``plotting``, ``viewer``;
- measuring it: ``metrics``, ``classifiers``, ``evaluate``, ``ablation``;
- around it: ``config`` (fast mode, data and cache folders), ``errors``, ``files`` (atomic
  writes), ``cli`` (the ``smlib`` command).

The course's checks and tools live beside the package, in ``course/``.
"""

__all__ = ["__version__"]

__version__ = "0.3.0"
