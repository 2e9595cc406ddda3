"""Cross-entropy optimisers over action sequences: CEM and its sample-efficient iCEM variant.

The optimisers know nothing about models: they ask a ``score`` callable for one value
per candidate (the CVaR of the augmented return) and return the sequence whose first
action the controller executes.  ``cem.kind`` picks one of them:

* ``cem``: truncated-normal CEM with a warm start (PETS; the paper's optimiser);
* ``icem``: iCEM (Pinneri et al., CoRL 2020): temporally correlated ("coloured")
  noise, a population that shrinks across iterations, elites kept across iterations
  and shifted across control steps, the best sequence so far and the mean always
  among the candidates.  It needs several times fewer samples for the same plans,
  which is what makes multi-seed studies affordable on a few CPU cores.

``cem.execute`` chooses what is executed: the single best sample (the paper: "the
first element of the most preferred sequence") or the mean of the last elites
(mbrl-lib's ``return_mean_elites``), which does not reward a lucky draw.

Both take an optional ``should_stop`` check, polled before every iteration: at a large
population one iteration takes seconds, and a cancel must not wait for the whole
optimisation (:class:`PlanningStopped`).  The check draws no random numbers, so a run
that is never stopped computes the very same numbers with or without it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Generator
from dataclasses import dataclass
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator


StopCheck = Callable[[], bool]


class PlanningStopped(Exception):
    """A planner's ``should_stop`` fired mid-optimisation; no action was chosen.

    The run loop turns it into :class:`casrl.run.RunStopped` (the episode in flight is
    abandoned, as a stop between environment steps abandons it).
    """


def check_stop(should_stop: StopCheck | None) -> None:
    """Raises :class:`PlanningStopped` when ``should_stop`` says so (None: never)."""
    if should_stop is not None and should_stop():
        raise PlanningStopped("stop requested while planning")


class CEMConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    kind: Literal["cem", "icem"] = Field("cem", description="cem = truncated-normal CEM, icem = Pinneri et al. 2020")
    population: int = Field(500, ge=2, le=1_000_000, description="candidates per iteration (iCEM: the first iteration's)")
    elites: int = Field(50, ge=1)
    iterations: int = Field(5, ge=1, le=100)
    smoothing: float = Field(0.1, ge=0.0, lt=1.0, description="weight of the previous mean/variance")
    truncation: float = Field(2.0, gt=0.0, description="samples truncated at this many sigmas (cem)")
    init_var_scale: float = Field(1 / 16, gt=0.0, description="initial variance = scale * (high - low)^2")
    warm_start: bool = True
    clip_variance_to_bounds: bool = Field(
        True, description="shrink the variance so truncated samples stay inside the action box (cem)"
    )
    execute: Literal["best", "elite_mean"] = Field(
        "best", description="best = the best sample seen (the paper); elite_mean = mean of the last elites"
    )
    # ---- iCEM ----------------------------------------------------------------------
    noise_beta: float = Field(2.0, ge=0.0, le=5.0, description="iCEM: coloured-noise exponent (0 = white)")
    population_decay: float = Field(1.25, ge=1.0, description="iCEM: population divided by this each iteration")
    keep_elites: float = Field(0.3, ge=0.0, le=1.0, description="iCEM: fraction of elites carried to the next iteration")
    shift_elites: float = Field(0.2, ge=0.0, le=1.0, description="iCEM: fraction of elites shifted to the next control step")
    add_mean: bool = Field(True, description="iCEM: the mean sequence is a candidate at the last iteration")

    @model_validator(mode="after")
    def _elites_fit(self) -> CEMConfig:
        if self.elites > self.population:
            raise ValueError(f"cem.elites ({self.elites}) must not exceed cem.population ({self.population})")
        return self

    def populations(self) -> list[int]:
        """Candidates scored at each iteration (fresh samples plus carried ones).

        iCEM divides the population by ``population_decay`` per iteration, never below
        twice the elites, so selection stays meaningful.
        """
        if self.kind == "cem":
            return [self.population] * self.iterations
        return [max(2 * self.elites, int(self.population / self.population_decay**i)) for i in range(self.iterations)]


def colored_noise(
    n: int, horizon: int, act_dim: int, beta: float, generator: torch.Generator, device: torch.device | None = None
) -> torch.Tensor:
    """Unit-variance Gaussian noise with power spectrum ~ 1/f^beta along the horizon: ``(n, horizon, act_dim)``.

    The construction of ``colorednoise.powerlaw_psd_gaussian`` in torch: white complex
    Gaussians scaled by ``f^(-beta/2)`` (frequencies below 1/horizon clipped), one
    inverse rFFT over the time axis, normalised by the theoretical standard deviation.
    """
    if beta == 0.0 or horizon == 1:
        return torch.randn(n, horizon, act_dim, generator=generator, device=device)
    f = torch.fft.rfftfreq(horizon, device=device)
    f = f.clamp_min(1.0 / horizon)
    scale = f ** (-beta / 2.0)
    w = scale[1:].clone()
    if horizon % 2 == 0:
        w[-1] /= 2.0
    sigma = 2.0 * torch.sqrt((w**2).sum()) / horizon
    shape = (n, act_dim, f.numel())
    real = torch.randn(shape, generator=generator, device=device) * scale
    imag = torch.randn(shape, generator=generator, device=device) * scale
    if horizon % 2 == 0:
        imag[..., -1] = 0.0
        real[..., -1] *= math.sqrt(2.0)
    imag[..., 0] = 0.0
    real[..., 0] *= math.sqrt(2.0)
    x = torch.fft.irfft(torch.complex(real, imag), n=horizon, dim=-1) / sigma
    return x.transpose(1, 2).contiguous()


@dataclass
class _Search:
    """The sampling distribution and the best sequence so far, refitted to each iteration's elites."""

    mean: torch.Tensor
    var: torch.Tensor
    best_seq: torch.Tensor
    best_val: float = -float("inf")

    def __post_init__(self) -> None:
        self.elites = self.mean[None]

    def refit(self, samples: torch.Tensor, values: torch.Tensor, elites: int, smoothing: float) -> None:
        top_val, top_idx = torch.topk(values, elites)
        if float(top_val[0]) > self.best_val:
            self.best_val, self.best_seq = float(top_val[0]), samples[top_idx[0]].clone()
        self.elites = samples[top_idx]
        self.mean = smoothing * self.mean + (1 - smoothing) * self.elites.mean(0)
        self.var = smoothing * self.var + (1 - smoothing) * self.elites.var(0, unbiased=False)

    def chosen(self, execute: str) -> torch.Tensor:
        return self.best_seq if execute == "best" else self.elites.mean(0)


def drive(
    searches: list[Generator[torch.Tensor, torch.Tensor, torch.Tensor]],
    score: Callable[[list[torch.Tensor]], list[torch.Tensor]],
    iterations: int,
    should_stop: StopCheck | None = None,
) -> list[torch.Tensor]:
    """Runs ``searches`` (:meth:`CEM.search`) in step: each iteration, ``score`` gets every search's
    candidates and returns their values in the same order; returns each search's chosen sequence.

    ``should_stop`` is polled before each iteration's draws.  One search is
    :meth:`CEM.optimize`; several are lockstep evaluation (``MPCPlanner.plan_many``).
    """
    check_stop(should_stop)
    samples = [next(s) for s in searches]
    for i in range(iterations):
        values = score(samples)
        if i + 1 < iterations:
            check_stop(should_stop)  # before the next iteration's draws
        chosen, samples = [], []
        for search, v in zip(searches, values):
            try:
                samples.append(search.send(v))
            except StopIteration as done:
                chosen.append(done.value)
        if chosen:
            return chosen
    raise AssertionError("a search runs cfg.iterations iterations")


class CEM:
    """Both optimisers behind one interface (``optimize``, ``reset``, ``state_dict``)."""

    def __init__(
        self,
        cfg: CEMConfig,
        low: torch.Tensor,
        high: torch.Tensor,
        horizon: int,
        generator: torch.Generator,
    ) -> None:
        self.cfg, self.horizon, self.generator = cfg, horizon, generator
        self.low, self.high = low.float(), high.float()
        self.init_var = cfg.init_var_scale * (self.high - self.low) ** 2
        self._warm: torch.Tensor | None = None
        self._shifted: torch.Tensor | None = None  # iCEM: elites handed to the next control step

    def reset(self) -> None:
        """New episode: forget the warm start."""
        self._warm = None
        self._shifted = None

    def _initial_mean(self) -> torch.Tensor:
        centre = ((self.low + self.high) / 2).expand(self.horizon, -1).clone()
        if self.cfg.warm_start and self._warm is not None:
            centre[:-1] = self._warm[1:]
        return centre

    def optimize(
        self, score: Callable[[torch.Tensor], torch.Tensor], should_stop: StopCheck | None = None
    ) -> torch.Tensor:
        """Return the ``(horizon, act_dim)`` sequence to execute the first action of.

        ``should_stop`` is polled before each iteration; when it fires,
        :class:`PlanningStopped` is raised and the warm start is left as it was.
        """
        return drive([self.search()], lambda samples: [score(samples[0])], self.cfg.iterations, should_stop)[0]

    def search(self) -> Generator[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The optimisation as ask and tell: yields each iteration's candidates, is sent their
        scores, and returns the chosen sequence (``StopIteration.value``).

        Why a generator: lockstep evaluation drives one search per evaluation cell and
        scores every cell's candidates in one batched rollout (``MPCPlanner.plan_many``);
        :meth:`optimize` drives a single search with the same calls in the same order, so
        both compute the same numbers from the same random stream.  The warm start is
        updated only when the search returns: an abandoned search (a stop) leaves it as it was.
        """
        if self.cfg.kind == "icem":
            return self._search_icem()
        return self._search_cem()

    def _search(self) -> _Search:
        mean = self._initial_mean()
        return _Search(mean, self.init_var.expand_as(mean).clone(), mean)

    def _search_cem(self) -> Generator[torch.Tensor, torch.Tensor, torch.Tensor]:
        cfg = self.cfg
        s = self._search()
        a = cfg.truncation
        for _ in range(cfg.iterations):
            if cfg.clip_variance_to_bounds:
                room = torch.minimum(s.mean - self.low, self.high - s.mean).clamp_min(0.0)
                s.var = torch.minimum(s.var, (room / a) ** 2)
            noise = torch.empty((cfg.population, *s.mean.shape), device=s.mean.device)
            torch.nn.init.trunc_normal_(noise, 0.0, 1.0, -a, a, generator=self.generator)
            samples = s.mean + s.var.sqrt() * noise
            s.refit(samples, (yield samples), cfg.elites, cfg.smoothing)
        self._warm = s.chosen(cfg.execute)
        return self._warm

    def _search_icem(self) -> Generator[torch.Tensor, torch.Tensor, torch.Tensor]:
        cfg = self.cfg
        s = self._search()
        carried: torch.Tensor | None = None
        pops = cfg.populations()
        n_keep = int(round(cfg.keep_elites * cfg.elites))
        for i, pop in enumerate(pops):
            extra = []
            if i == 0 and self._shifted is not None and cfg.warm_start:
                extra.append(self._shifted)
            if carried is not None and n_keep:
                extra.append(carried[:n_keep])
            if i > 0:
                extra.append(s.best_seq[None])  # the best so far is always a candidate
            if i == len(pops) - 1 and cfg.add_mean:
                extra.append(s.mean[None])
            fixed = torch.cat(extra) if extra else s.mean.new_zeros(0, *s.mean.shape)
            fresh = max(cfg.elites, pop - fixed.shape[0])
            noise = colored_noise(fresh, self.horizon, s.mean.shape[-1], cfg.noise_beta, self.generator, s.mean.device)
            samples = torch.cat([s.mean + s.var.sqrt() * noise, fixed]).clamp(self.low, self.high)
            s.refit(samples, (yield samples), cfg.elites, cfg.smoothing)
            carried = s.elites
        n_shift = int(round(cfg.shift_elites * cfg.elites))
        if n_shift:
            # shifted one step; the new last action is drawn around the centre of the box
            tail = ((self.low + self.high) / 2).expand(n_shift, 1, -1)
            tail = tail + self.init_var.sqrt() * torch.randn(tail.shape, generator=self.generator, device=tail.device)
            self._shifted = torch.cat([s.elites[:n_shift, 1:], tail.clamp(self.low, self.high)], 1)
        self._warm = s.chosen(cfg.execute)
        return self._warm

    @property
    def warm(self) -> torch.Tensor | None:
        """The sequence the last optimisation chose (the next one's warm start), for diagnostics."""
        return self._warm

    def state_dict(self) -> dict:
        return {"warm": self._warm, "shifted": self._shifted}

    def load_state_dict(self, state: dict) -> None:
        self._warm = state["warm"]
        self._shifted = state.get("shifted")
