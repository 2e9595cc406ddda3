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
