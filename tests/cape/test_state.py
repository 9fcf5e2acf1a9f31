"""cape.state: the one feature rule, and its inverse for the dynamics head."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cape_sims.pusht import GENERATOR, STATE_NAMES

from cape.errors import CapeInputError
from cape.state import state_feature_names, state_features, state_from_features


def test_the_state_comes_back_from_its_features() -> None:
    rng = np.random.default_rng(0)
    state = np.concatenate([rng.uniform(0, 512, (20, 4)), rng.uniform(-np.pi, np.pi, (20, 1))], 1)
    names = state_feature_names(STATE_NAMES, GENERATOR)
    back = state_from_features(torch.tensor(state_features(state, STATE_NAMES, GENERATOR)), names, STATE_NAMES)
    assert np.allclose(back.numpy(), state, atol=1e-3)


def test_a_state_the_features_do_not_hold_is_named() -> None:
    with pytest.raises(CapeInputError, match=r"\['block_angle'\] cannot be read"):
        state_from_features(torch.zeros(3), ("block_x", "sin(block_angle)", "block_y"), ("block_x", "block_angle"))
