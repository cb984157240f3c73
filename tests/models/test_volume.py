"""Volume renderer: hand-computed compositing, dense/packed agreement, empty rays, early stop."""

import math

import torch

from radiance.renderers.volume import composite_dense, composite_packed, visibility_packed, weights_packed


def test_two_sample_ray_matches_hand_computation() -> None:
    sigmas = torch.tensor([[1.0, 2.0]])
    t_starts = torch.tensor([[1.0, 1.5]])
    t_ends = torch.tensor([[1.5, 2.5]])
    rgbs = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    bg = torch.tensor([0.0, 0.0, 1.0])
    out = composite_dense(rgbs, sigmas, t_starts, t_ends, bg)

    a1 = 1 - math.exp(-0.5)
    a2 = 1 - math.exp(-2.0)
    w1, w2 = a1, math.exp(-0.5) * a2
    acc = w1 + w2
    assert torch.allclose(out["weights"], torch.tensor([[w1, w2]]), atol=1e-6)
    assert torch.allclose(out["opacity"], torch.tensor([acc]), atol=1e-6)
    assert torch.allclose(out["rgb"], torch.tensor([[w1, w2, 1 - acc]]), atol=1e-6)
    assert torch.allclose(out["depth"], torch.tensor([(w1 * 1.25 + w2 * 2.0) / acc]), atol=1e-6)


def test_dense_and_packed_agree_and_empty_rays_show_background() -> None:
    g = torch.Generator().manual_seed(3)
    r, s = 5, 9
    sigmas = torch.rand(r, s, generator=g) * 4
    edges = torch.sort(torch.rand(r, s + 1, generator=g) * 3 + 1, dim=-1).values
    rgbs = torch.rand(r, s, 3, generator=g)
    bg = torch.tensor([0.2, 0.4, 0.6])
    dense = composite_dense(rgbs, sigmas, edges[:, :-1], edges[:, 1:], bg)

    # Packed: same rays plus one extra ray (index r) that has no samples at all.
    ray_indices = torch.arange(r).repeat_interleave(s)
    packed = composite_packed(
        rgbs.reshape(-1, 3), sigmas.reshape(-1), edges[:, :-1].reshape(-1), edges[:, 1:].reshape(-1),
        ray_indices, r + 1, bg,
    )
    for key in ("rgb", "opacity", "depth"):
        assert torch.allclose(dense[key], packed[key][:r], atol=1e-5), key
    assert torch.allclose(packed["rgb"][r], bg)
    assert packed["opacity"][r] == 0


def test_packed_gradients_reach_every_sample() -> None:
    sigmas = torch.tensor([0.5, 1.0, 3.0, 0.2], requires_grad=True)
    rgbs = torch.rand(4, 3, requires_grad=True)
    t0 = torch.tensor([0.0, 0.1, 0.0, 0.3])
    t1 = t0 + 0.1
    out = composite_packed(rgbs, sigmas, t0, t1, torch.tensor([0, 0, 1, 1]), 2, 1.0)
    out["rgb"].sum().backward()
    assert sigmas.grad is not None and torch.all(sigmas.grad != 0)
    assert rgbs.grad is not None and torch.all(rgbs.grad.abs().sum(-1) > 0)


def test_visibility_drops_samples_behind_an_opaque_one() -> None:
    # Ray 0: an almost opaque sample first, so the two behind it are invisible. Ray 1: thin fog.
    alphas = torch.tensor([0.99999, 0.5, 0.5, 0.1, 0.1])
    ray_indices = torch.tensor([0, 0, 0, 1, 1])
    mask = visibility_packed(alphas, ray_indices, 2, early_stop_eps=1e-3)
    assert mask.tolist() == [True, False, False, True, True]
    _, trans, _ = weights_packed(torch.tensor([1.0, 1.0]), torch.zeros(2), torch.ones(2), torch.tensor([0, 1]), 2)
    assert torch.allclose(trans, torch.ones(2))  # each ray starts with full transmittance


def test_distortion_matches_the_pairwise_sum_and_rewards_a_concentrated_ray():
    from radiance.renderers.volume import distortion_packed

    g = torch.Generator().manual_seed(0)
    counts = [5, 1, 7]
    ray_indices = torch.repeat_interleave(torch.arange(3), torch.tensor(counts))
    edges = [torch.sort(torch.rand(c + 1, generator=g, dtype=torch.float64)).values for c in counts]
    t_starts = torch.cat([e[:-1] for e in edges])
    t_ends = torch.cat([e[1:] for e in edges])
    w = torch.rand(t_starts.shape[0], generator=g, dtype=torch.float64) * 0.3
    got = distortion_packed(w, t_starts, t_ends, ray_indices, 3)
    mid = 0.5 * (t_starts + t_ends)
    for r in range(3):
        m = ray_indices == r
        wr, mr = w[m], mid[m]
        want = (wr[:, None] * wr[None, :] * (mr[:, None] - mr[None, :]).abs()).sum() \
            + (wr**2 * (t_ends[m] - t_starts[m])).sum() / 3.0
        assert torch.allclose(got[r], want, atol=1e-12), (r, got[r], want)
    # The same total weight in one interval scores lower than spread over the ray.
    starts = torch.linspace(0.0, 0.9, 10, dtype=torch.float64)
    spread = distortion_packed(torch.full((10,), 0.1, dtype=torch.float64), starts, starts + 0.1,
                               torch.zeros(10, dtype=torch.int64), 1)
    one = torch.zeros(10, dtype=torch.float64)
    one[4] = 1.0
    peaked = distortion_packed(one, starts, starts + 0.1, torch.zeros(10, dtype=torch.int64), 1)
    assert float(peaked[0]) < 0.2 * float(spread[0])


def test_depth_at_opacity_reads_the_crossing_sample_and_several_levels_agree_with_one_at_a_time():
    from radiance.renderers.volume import depth_at_opacity_packed, depths_at_opacities_packed

    # Ray 0: two samples of weight 0.25 and 0.5 over [1, 2) and [2, 4); ray 1 holds no light.
    weights = torch.tensor([0.25, 0.5, 0.0])
    t_starts, t_ends = torch.tensor([1.0, 2.0, 1.0]), torch.tensor([2.0, 4.0, 3.0])
    rays = torch.tensor([0, 0, 1])
    default = torch.full((2,), 9.0)
    half = depth_at_opacity_packed(weights, t_starts, t_ends, rays, 2, torch.tensor([0.375, 0.375]), default)
    # 0.375 is reached a quarter of the way into the second sample; ray 1 never gets there.
    assert torch.allclose(half, torch.tensor([2.5, 9.0]))
    assert torch.allclose(depth_at_opacity_packed(weights, t_starts, t_ends, rays, 2, torch.tensor([0.1, 0.1]),
                                                  default), torch.tensor([1.4, 9.0]))

    g = torch.Generator().manual_seed(4)
    n, s = 50, 12
    w = torch.rand(n * s, generator=g) * 0.15
    starts = torch.sort(torch.rand(n, s, generator=g), dim=-1).values
    ends = starts + 0.01
    rays = torch.arange(n).repeat_interleave(s)
    opacity = torch.zeros(n).index_add(0, rays, w)
    levels = (0.5 * opacity, torch.full((n,), 0.05), 0.02 * opacity, 0.98 * opacity, torch.full((n,), 5.0))
    far = torch.full((n,), 2.0)
    together = depths_at_opacities_packed(w, starts.reshape(-1), ends.reshape(-1), rays, n, levels, far)
    for level, got in zip(levels, together):
        assert torch.equal(got, depth_at_opacity_packed(w, starts.reshape(-1), ends.reshape(-1), rays, n, level, far))
    assert bool((together[2] <= together[0]).all() and (together[0] <= together[3]).all())
    assert torch.equal(together[4], far)  # a level no ray reaches
    assert depths_at_opacities_packed(w[:0], starts.reshape(-1)[:0], ends.reshape(-1)[:0], rays[:0], n, levels,
                                      far)[1].equal(far)
