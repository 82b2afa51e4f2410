"""The 132 feature channels and the diffused channels (smlib.layout)."""

import numpy as np
import pytest
import torch

from smlib import layout


def test_channel_blocks_tile_the_feature_frame_without_overlap():
    owner = np.full(layout.N_FEATURES, -1)
    for i, block in enumerate((layout.ROTATION_CHANNELS, layout.ROOT_CHANNELS, layout.CONTACT_CHANNELS)):
        assert (owner[block] == -1).all()
        owner[block] = i
    assert (owner >= 0).all() and layout.N_FEATURES == 132 and layout.N_MOTION == 128
    root = np.arange(layout.N_FEATURES)[layout.ROOT_CHANNELS]
    assert list(np.arange(layout.N_FEATURES)[layout.POSITION_CHANNELS]) == list(root[:3])
    assert layout.YAW_CHANNEL == root[3] and set(layout.GROUND_CHANNELS) == {root[0], root[2]}


@pytest.mark.parametrize("multitask", [True, False])
@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_to_and_from_diffused_round_trip(multitask, backend):
    rng = np.random.default_rng(0)
    rot, root = rng.normal(size=(2, 104, 16)), rng.normal(size=(2, layout.N_ROOT, 16))
    if backend == "torch":
        rot, root = torch.from_numpy(rot), torch.from_numpy(root)
    x0 = layout.to_diffused(rot, root, multitask)
    assert x0.shape == (2, layout.n_diffused(104, multitask), 16)
    back_rot, back_root = layout.from_diffused(x0, multitask)
    assert np.array_equal(np.asarray(back_rot), np.asarray(rot))
    if multitask:  # the multi-task model's root comes from its head, not the diffused channels
        assert back_root is None and layout.n_diffused(104, True) == 104
    else:
        assert np.array_equal(np.asarray(back_root), np.asarray(root))
