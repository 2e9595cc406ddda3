"""Episodic replay and the ANP's context/target sampling, with prioritised unsafe data.

The ANP learns from *episodes*, not pooled transitions: every context/target pair must
come from one disturbance (one episode), which is what lets the latent z identify it.
Unsafe transitions are rare because the planner avoids them; with prioritisation
switched on they always enter the target set first (paper Sec. IV), so the likelihood
is trained on every one of them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class Episode:
    obs: torch.Tensor  # (T, D)
    act: torch.Tensor  # (T, A)
    next_obs: torch.Tensor  # (T, D)
    unsafe: torch.Tensor  # (T,) bool: the transition ends in an unsafe state
    extras: dict[str, torch.Tensor] = field(default_factory=dict)  # cached model inputs/targets

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    def to_dict(self) -> dict:
        return {"obs": self.obs, "act": self.act, "next_obs": self.next_obs, "unsafe": self.unsafe, "extras": self.extras}

    @classmethod
    def from_dict(cls, d: dict) -> Episode:
        return cls(d["obs"], d["act"], d["next_obs"], d["unsafe"], dict(d.get("extras", {})))


class EpisodicReplay:
    """The last ``capacity`` episodes (the authors' code replays the last 100).

    The first ``pinned`` episodes, if any, are kept for good outside the cap: CASRL's
    T_pre episodes with ``anp.replay_pretrain_pinned``.
    """

    def __init__(self, capacity: int = 100) -> None:
        self.capacity = capacity
        self.pinned = 0
        self.episodes: list[Episode] = []

    def pin(self) -> None:
        """Every episode held now stays, whatever is added later."""
        self.pinned = len(self.episodes)

    def add(self, episode: Episode) -> None:
        self.episodes.append(episode)
        extra = len(self.episodes) - self.pinned - self.capacity
        if extra > 0:
            del self.episodes[self.pinned : self.pinned + extra]

    def __len__(self) -> int:
        return len(self.episodes)

    def transitions(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        eps = self.episodes
        return (
            torch.cat([e.obs for e in eps]),
            torch.cat([e.act for e in eps]),
            torch.cat([e.next_obs for e in eps]),
            torch.cat([e.unsafe for e in eps]),
        )

    def state_dict(self) -> dict:
        out = {"capacity": self.capacity, "episodes": [e.to_dict() for e in self.episodes]}
        if self.pinned:  # absent in every checkpoint written before pinning existed
            out["pinned"] = self.pinned
        return out

    def load_state_dict(self, state: dict) -> None:
        self.capacity = state["capacity"]
        self.pinned = int(state.get("pinned", 0))
        self.episodes = [Episode.from_dict(d) for d in state["episodes"]]


def split_context_target(
    unsafe: torch.Tensor,
    generator: torch.Generator,
    max_context: int = 100,
    extra_targets: int = 50,
    prioritized: bool = True,
    extra_weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of a context set C and a target set T (a superset of C) for one episode.

    |C| ~ U[1, max_context) (capped by the data); T = C plus up to ``extra_targets`` more
    points.  With ``prioritized``, every unsafe transition goes into T first and C is
    drawn from the safe ones (the paper: unsafe data first into T, then safe data
    uniformly into C and T); without it C and T are uniform over all transitions.

    ``extra_weights`` (one per transition, >= 0; ``anp.residual_targets``) draws the extra
    targets from what C left, without replacement, with probability proportional to the
    weight instead of uniformly.  C stays uniform either way: the planner's context is
    the episode's recent transitions, whatever they hold, so g must learn to read such a
    context; only what g is asked to predict moves towards where the weights are.  Without
    weights the draws are those of the paper's rule, call for call.
    """
    n = int(unsafe.shape[0])
    if n == 0:
        empty = torch.empty(0, dtype=torch.long)
        return empty, empty
    hi = max(2, min(max_context, n))
    n_ctx = int(torch.randint(1, hi, (1,), generator=generator))
    if prioritized:
        unsafe_idx = torch.nonzero(unsafe, as_tuple=False).flatten()
        safe_idx = torch.nonzero(~unsafe, as_tuple=False).flatten()
        pool = safe_idx[torch.randperm(safe_idx.numel(), generator=generator)]
        n_ctx = min(n_ctx, pool.numel())
        ctx = pool[:n_ctx]
        n_extra = min(extra_targets, pool.numel() - n_ctx)
        target = torch.cat([unsafe_idx, ctx, _extras(pool, n_ctx, n_extra, extra_weights, generator)])
        if ctx.numel() == 0:  # an all-unsafe episode still gives the latent path a context
            ctx = unsafe_idx[:1]
        return ctx, target
    pool = torch.randperm(n, generator=generator)
    n_ctx = min(n_ctx, n)
    n_extra = min(extra_targets, n - n_ctx)
    return pool[:n_ctx], torch.cat([pool[:n_ctx], _extras(pool, n_ctx, n_extra, extra_weights, generator)])


def _extras(pool: torch.Tensor, n_ctx: int, n_extra: int, weights: torch.Tensor | None,
            generator: torch.Generator) -> torch.Tensor:
    """The ``n_extra`` extra targets from ``pool[n_ctx:]``: its head (uniform, as ``pool`` is a random
    permutation) or, with ``weights``, a draw without replacement proportional to them.

    Every candidate keeps a floor of 1e-6 of the mean weight, so a draw of more extras than there
    are transitions with weight above zero is still defined (the zero-weight ones come last).
    """
    rest = pool[n_ctx:]
    if weights is None or n_extra <= 0:
        return rest[:n_extra]
    w = weights[rest].double().clamp_min(0.0)
    w = w + 1e-6 * w.mean().clamp_min(torch.finfo(torch.float64).tiny)
    return rest[torch.multinomial(w, n_extra, replacement=False, generator=generator)]


def pad_sets(
    xs: list[torch.Tensor], ys: list[torch.Tensor]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Stack variable-size sets into ``(B, N, d)`` tensors and a boolean mask."""
    n = max(1, max(x.shape[0] for x in xs))
    B, dx, dy = len(xs), xs[0].shape[-1], ys[0].shape[-1]
    X = torch.zeros(B, n, dx)
    Y = torch.zeros(B, n, dy)
    mask = torch.zeros(B, n, dtype=torch.bool)
    for i, (x, y) in enumerate(zip(xs, ys)):
        k = x.shape[0]
        X[i, :k], Y[i, :k], mask[i, :k] = x, y, True
    return X, Y, mask
