"""Synthetic Xia-like clips for tests that need plausible features without the data."""

from __future__ import annotations

import numpy as np

from smlib.download import checksums

SUBSET = sorted(checksums())  # the 56 public file names


def synthetic_clip(n_frames: int, seed: int) -> np.ndarray:
    """Plausible raw features [T, 132]: unit quaternions (5 identity joints), root, 0/1 contacts."""
    rng = np.random.default_rng(seed)
    quats = np.cumsum(rng.normal(0, 0.05, (n_frames, 31, 4)), axis=0) + [1, 0, 0, 0]
    quats[:, [16, 22, 23, 29, 30]] = [1, 0, 0, 0]
    quats /= np.linalg.norm(quats, axis=-1, keepdims=True)
    root = np.cumsum(rng.normal(0, 1, (n_frames, 4)), axis=0) + [0, 17, 0, 0]
    contacts = (rng.random((n_frames, 4)) < 0.5).astype(float)
    return np.concatenate([quats.reshape(n_frames, 124), root, contacts], axis=1)


def synthetic_subset(seed: int = 0) -> tuple[list[str], list[np.ndarray]]:
    """The 56 subset names with synthetic clips of 20..95 frames."""
    lengths = np.random.default_rng(seed).integers(20, 96, len(SUBSET))
    return SUBSET, [synthetic_clip(int(n), seed + i) for i, n in enumerate(lengths)]

