import pytest
import torch

from casrl.buffer import Episode, EpisodicReplay, pad_sets, split_context_target


def _unsafe_mask(n: int, unsafe_at: list[int]) -> torch.Tensor:
    m = torch.zeros(n, dtype=torch.bool)
    m[unsafe_at] = True
    return m


def test_prioritized_sampling_puts_every_unsafe_transition_in_the_targets():
    unsafe = _unsafe_mask(200, [3, 77, 150, 151, 199])
    g = torch.Generator().manual_seed(0)
    for _ in range(200):
        ctx, tgt = split_context_target(unsafe, g, max_context=100, extra_targets=20, prioritized=True)
        assert set(torch.nonzero(unsafe).flatten().tolist()) <= set(tgt.tolist())
        assert set(ctx.tolist()) <= set(tgt.tolist())  # targets are a superset of the context
        assert not unsafe[ctx].any()  # the context is drawn from safe data
        assert len(set(tgt.tolist())) == len(tgt)


def test_uniform_sampling_often_misses_unsafe_transitions():
    unsafe = _unsafe_mask(200, [3, 77, 150, 151, 199])
    g = torch.Generator().manual_seed(0)
    complete = 0
    for _ in range(200):
        ctx, tgt = split_context_target(unsafe, g, max_context=100, extra_targets=20, prioritized=False)
        assert set(ctx.tolist()) <= set(tgt.tolist())
        complete += set(torch.nonzero(unsafe).flatten().tolist()) <= set(tgt.tolist())
    assert complete < 100  # the ablation really is different


def test_context_size_is_uniform_in_range():
    unsafe = torch.zeros(300, dtype=torch.bool)
    g = torch.Generator().manual_seed(1)
    sizes = [split_context_target(unsafe, g, max_context=100, prioritized=False)[0].numel() for _ in range(500)]
    assert min(sizes) >= 1 and max(sizes) <= 99
    assert min(sizes) <= 5 and max(sizes) >= 95


def test_replay_keeps_the_last_episodes_and_round_trips():
    r = EpisodicReplay(capacity=3)
    for i in range(5):
        r.add(Episode(torch.full((2, 1), float(i)), torch.zeros(2, 1), torch.zeros(2, 1), torch.zeros(2, dtype=torch.bool)))
    assert [float(e.obs[0, 0]) for e in r.episodes] == [2.0, 3.0, 4.0]
    r2 = EpisodicReplay()
    r2.load_state_dict(r.state_dict())
    assert [float(e.obs[0, 0]) for e in r2.episodes] == [2.0, 3.0, 4.0]


def test_pad_sets_masks_padding():
    X, Y, M = pad_sets([torch.ones(2, 3), torch.ones(4, 3)], [torch.ones(2, 1), torch.ones(4, 1)])
    assert X.shape == (2, 4, 3) and M.sum().item() == 6 and not M[0, 2:].any()


def _draws(unsafe, weights, prioritized, n=300, seed=2):
    g = torch.Generator().manual_seed(seed)
    return [split_context_target(unsafe, g, max_context=100, extra_targets=20, prioritized=prioritized,
                                 extra_weights=weights) for _ in range(n)]


@pytest.mark.parametrize("prioritized", [True, False])
def test_residual_weights_draw_the_extra_targets_where_h_is_wrong_and_leave_the_context_uniform(prioritized):
    """anp.residual_targets: ten transitions carry 1000 times the others' weight (h's squared residual)."""
    unsafe = _unsafe_mask(200, [3, 77, 150])
    hot = list(range(100, 110))
    weights = torch.full((200,), 0.001)
    weights[hot] = 1.0
    hot_set = set(hot)
    for label, w in (("weighted", weights), ("uniform", None)):
        covered, ctx_hot, ctx_cold = 0, 0, 0
        for ctx, tgt in _draws(unsafe, w, prioritized):
            c, t = set(ctx.tolist()), set(tgt.tolist())
            assert c <= t and len(t) == len(tgt)
            if prioritized:
                assert set(torch.nonzero(unsafe).flatten().tolist()) <= t
            covered += hot_set <= t
            ctx_hot += len(c & hot_set)
            ctx_cold += len(c - hot_set)
        share = ctx_hot / (ctx_hot + ctx_cold)
        assert abs(share - len(hot) / (200 - (3 if prioritized else 0))) < 0.01, label  # C: uniform either way
        if label == "weighted":
            assert covered >= 0.95 * 300
        else:
            assert covered <= 0.05 * 300  # a uniform draw rarely holds all ten


def test_residual_weights_still_fill_the_extras_when_few_weights_are_above_zero():
    unsafe = torch.zeros(60, dtype=torch.bool)
    weights = torch.zeros(60)
    weights[[5, 6]] = 2.0
    for ctx, tgt in _draws(unsafe, weights, True, n=50):
        assert len(set(tgt.tolist())) == len(tgt) == min(60, ctx.numel() + 20)
