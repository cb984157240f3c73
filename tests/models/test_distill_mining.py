"""The march fit's outline mining: which teacher rays count as hard, and how batches draw them."""

import pytest
import torch

from radiance.distill import FitConfig, Teacher, batch_draw, hard_rays
from radiance.errors import RadianceError
from radiance.scene import SceneBox

SCENE = SceneBox((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5), 0.5, 3.0)  # box side 1: spreads in box sides


def _teacher(opacity, near, back):
    opacity, near, back = (torch.tensor(x, dtype=torch.float32) for x in (opacity, near, back))
    depth = 0.5 * (near + back)
    zero = torch.zeros_like(depth)
    return Teacher(depth, near, opacity, near, back, zero, zero, depth, depth)


def test_hard_rays_are_the_lit_ones_whose_light_spreads_wide():
    # 0: a matte surface (narrow); 1: light over two surfaces 0.1 apart; 2: a soft rim, half its
    # light over 0.08; 3: the backdrop (no light, a span of 0.3 box sides); 4: a narrow rim.
    seen = _teacher([1.0, 1.0, 0.5, 0.0, 0.5], [1.00, 1.00, 1.00, 2.7, 1.0], [1.01, 1.10, 1.08, 3.0, 1.02])
    assert hard_rays(seen, SCENE, spread=0.06).tolist() == [1, 2]
    assert hard_rays(seen, SCENE, spread=0.09).tolist() == [1]


def test_batches_draw_the_mined_share_from_the_hard_rays_and_none_without_mining():
    n = 1000
    back = torch.full((n,), 1.005)
    back[:50] = 1.2  # 5 % of the rays are hard
    seen = _teacher([1.0] * n, [1.0] * n, back.tolist())
    hard = set(range(50))
    mined = batch_draw(seen, n, SCENE, FitConfig(mine_share=0.25, mine_spread=0.04), torch.Generator().manual_seed(3))
    idx = mined(1024)
    assert idx.shape == (1024,) and int(idx.min()) >= 0 and int(idx.max()) < n
    share = sum(int(i) in hard for i in idx) / 1024
    assert 0.25 <= share < 0.25 + 0.1  # the mined quarter plus the uniform part's ~5 %
    # mine_share 0 draws exactly what a uniform draw of the same generator does
    plain = batch_draw(seen, n, SCENE, FitConfig(mine_share=0.0), torch.Generator().manual_seed(3))(1024)
    assert torch.equal(plain, torch.randint(0, n, (1024,), generator=torch.Generator().manual_seed(3)))


def test_a_mine_share_outside_zero_to_one_is_refused():
    for bad in (-0.1, 1.0):
        with pytest.raises(RadianceError, match="mine_share"):
            FitConfig(mine_share=bad)
