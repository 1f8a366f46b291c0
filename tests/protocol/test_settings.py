"""What follows from the protocol choices before any server starts: the long-lived items."""

from __future__ import annotations

import numpy as np
import pytest

from swarmshare.protocol.control import (
    Formation,
    Scales,
    agent_dynamics,
    formation_model,
    joint_model,
)
from swarmshare.protocol.settings import MASK_BLOCK, Items, Settings, mask_block, zero_mask_scale


def test_items_are_the_plan_gain_of_degree_t_and_mask_blocks_of_degree_2t() -> None:
    formation = Formation(agents=6, plan_steps=4, horizon=10)
    scales = Scales.nominal(formation)
    settings = Settings(threshold=4)
    items = Items.of(settings, formation, scales)
    assert items.shape("gain.0") == (2 * 6 * 4, 4 * 6 * (10 + 4))
    assert items.shape("zero.7") == (MASK_BLOCK, 2 * 6 * 4) == (MASK_BLOCK, items.mask_width)
    assert (items.degree("gain.0"), items.degree("zero.0"), items.degree("zero.12")) == (4, 8, 8)
    # a mask is the sum of t + 1 dealers' sharings, each sum_k x^k R_k of t parts R_k: its
    # middle coefficients sum t of theirs
    spread = np.sqrt(5) * np.sqrt(4)
    assert items.scale("zero.3") == pytest.approx(zero_mask_scale(settings, scales) * spread)
    assert items.scale("gain.0") == settings.noise.share_ratio * scales["g"]
    assert items.degree("gain.1") is None  # without refresh the mission is one epoch


def test_refresh_epochs_are_whole_mask_blocks_and_each_adds_t_plus_1_dealers_sharings() -> None:
    formation = Formation(agents=6, plan_steps=4, horizon=10)
    settings = Settings(threshold=4)
    items = Items.of(settings, formation, Scales.nominal(formation), refresh_blocks=3)
    assert [items.epoch(b) for b in range(8)] == [0, 0, 0, 3, 3, 3, 6, 6]
    assert [items.degree(f"gain.{e}") for e in (0, 3, 6, 1, 4)] == [4, 4, 4, None, None]
    # every dealer's sharing of zero is of the gain's own scale, so that one honest dealer
    # hides as much as the gain's sharing did
    assert items.scale("gain.6") == pytest.approx(items.gain_scale * np.sqrt(1 + 2 * 5))


@pytest.mark.parametrize(
    "item", ["zero.", "zero.01", "zero.-1", "zero.²", "zero.1.5", "gains", "gain", "gain.x", ""]
)
def test_anything_but_a_canonical_block_is_not_an_item(item: str) -> None:
    assert mask_block(item) is None
    assert Items(4, (8, 8), 1.0, 1.0).degree(item) is None


def test_the_joint_model_assembled_from_the_agents_blocks_is_the_formation_model() -> None:
    formation = Formation(agents=5)
    whole = formation_model(formation)
    a, b = agent_dynamics(formation.dt_s)
    blocks = {i: {"a": a, "b": b} for i in range(5)}
    blocks[3] |= {"q": whole.q, "r": whole.r, "pf": whole.pf}
    model = joint_model(blocks, owner=3)
    for name in ("a", "b", "q", "r", "pf"):
        np.testing.assert_array_equal(getattr(model, name), getattr(whole, name))
