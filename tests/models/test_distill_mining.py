"""The march fit's outline mining: which teacher rays count as hard, and how batches draw them."""

import pytest
import torch

from radiance.distill import FitConfig, Teacher, batch_draw, hard_rays, outline_rays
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


def _depth_teacher(depth, opacity):
    depth, opacity = (torch.tensor(x, dtype=torch.float32) for x in (depth, opacity))
    zero = torch.zeros_like(depth)
    return Teacher(depth, depth, opacity, depth, depth, zero, zero, depth, depth)


def test_outline_rays_are_both_sides_of_a_depth_jump_in_their_own_view():
    # Two 3 x 4 views. View 0: a near surface (depth 1.0) in columns 0-1 over a far one (1.2) in
    # columns 2-3; view 1: one flat surface but for a pixel that holds too little light (at far).
    h, w = 3, 4
    d0 = [[1.0, 1.0, 1.2, 1.2]] * h
    d1 = [[1.5, 1.5, 1.5, 1.5], [1.5, 1.5, 1.5, 1.5], [1.5, 1.5, 1.5, 1.5]]
    depth = [x for row in d0 for x in row] + [x for row in d1 for x in row]
    opacity = [1.0] * 24
    opacity[12 + 5] = 0.2  # view 1, row 1, column 1: background
    # The rays in a shuffled order, as the pool holds them; one pixel (view 0, row 0, col 0) has no teacher.
    order = torch.randperm(24, generator=torch.Generator().manual_seed(0))
    order = order[order != 0]
    seen = _depth_teacher([depth[i] for i in order], [opacity[i] for i in order])
    hard = outline_rays(seen, order, h, w, SCENE, jump=0.1)
    got = sorted(int(order[i]) for i in hard)
    # view 0: columns 1 and 2 of every row; view 1: the background pixel and its four neighbours
    assert got == sorted([1, 2, 5, 6, 9, 10] + [12 + 5, 12 + 1, 12 + 9, 12 + 4, 12 + 6])
    # a jump under the threshold is no outline (view 0's 0.2; view 1's background is 1.5 from its
    # neighbours); views are never compared with each other (view 0's last column beside view 1's first)
    wide = sorted(int(order[i]) for i in outline_rays(seen, order, h, w, SCENE, jump=0.25))
    assert wide == sorted([12 + 5, 12 + 1, 12 + 9, 12 + 4, 12 + 6])
    # a draw with mine_by jump draws from the given rays
    fit = FitConfig(mine_share=0.5, mine_by="jump")
    idx = batch_draw(seen, 23, SCENE, fit, torch.Generator().manual_seed(1), hard=hard)(200)
    assert sum(int(i) in set(hard.tolist()) for i in idx) >= 100


def test_an_unknown_mining_criterion_is_refused():
    with pytest.raises(RadianceError, match="mine_by"):
        FitConfig(mine_by="edges")
    with pytest.raises(RadianceError, match="mine_jump"):
        FitConfig(mine_jump=0.0)
