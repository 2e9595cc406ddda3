"""The cart-pole's true dynamics over many rows at once: what the oracle plans with.

:func:`casrl.envs.cartpole_swingup.rk4_step` advances one simulator; a planner asks for
the next state of every candidate's row at every horizon step (about 80 rows x 20 steps
x 3 CEM iterations per control step at the study preset).  Two implementations of the
same RK4 (ZOH force, ``substeps`` equal sub-intervals, float64), chosen by device:

* :func:`rk4_rows_torch`, plain torch on an ``(N, 4)`` state: the environment's own
  integrator (:func:`~casrl.envs.cartpole_swingup.rk4_substeps`) on tensors, on any device
  with no host synchronisation.  On a CPU it is dispatch-bound (about 90 small ops per RK4
  sub-step): measured 430 ms per control step at the study preset, where the numpy
  path of the old bench took 131-146 ms.
* :func:`rk4_trajectory_cpu`, the same arithmetic as one compiled loop over rows and
  horizon steps (numba, which cannot take the generic function), for CPU tensors: about 9 ms per control step, compute-bound on ``sin``/``cos``.
  ``torch.compile`` of the torch version was as fast once compiled (5.7 ms) but took
  163 s to compile cold and 14 s from the on-disk cache, per process; numba's cached
  compile takes under a second.

Both agree with the environment's own integrator to float64 rounding (tests).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch

from casrl.envs.cartpole_swingup import CONTROL_DT, FRICTION, GRAVITY, rk4_substeps

__all__ = ["CartPoleDynamics", "rk4_rows_torch", "rk4_trajectory_cpu"]


def rk4_rows_torch(
    state: torch.Tensor,
    u: torch.Tensor,
    params: Mapping[str, float | torch.Tensor],
    dt: float = CONTROL_DT,
    substeps: int = 10,
    b: float = FRICTION,
    g: float = GRAVITY,
) -> torch.Tensor:
    """One control step for every row of ``state`` ``(N, 4)`` under forces ``u`` ``(N,)`` (N).

    ``params``' values are floats, or ``(N,)`` tensors of each row's own (lockstep cells)."""
    l, p_m, c_m = (params[k] if torch.is_tensor(params[k]) else float(params[k]) for k in ("l", "p_m", "c_m"))
    x, xd, th, thd = state.unbind(-1)
    out = rk4_substeps(x, xd, th, thd, u, l, p_m, c_m, dt / substeps, int(substeps), b, g, torch.sin, torch.cos)
    return torch.stack(out, -1)


_KERNEL = None


def _kernel():  # noqa: ANN202 - a numba dispatcher
    """The compiled loop over rows and horizon steps, built on first use (numba's import costs ~0.5 s)."""
    global _KERNEL
    if _KERNEL is None:
        from numba import njit

        @njit(cache=True)
        def rk4_trajectory(state0, u, ls, p_ms, c_ms, dt, substeps, b, g, out):  # noqa: ANN001, ANN202
            h = dt / substeps
            for i in range(state0.shape[0]):
                l, p_m = ls[i], p_ms[i]  # row i's episode (one episode, or a lockstep cell's)
                m_tot = c_ms[i] + p_m
                x, xd, th, thd = state0[i, 0], state0[i, 1], state0[i, 2], state0[i, 3]
                for t in range(u.shape[0]):
                    ui = u[t, i]
                    for _ in range(substeps):
                        s, c = np.sin(th), np.cos(th)
                        den, fo = 4.0 * m_tot - 3.0 * p_m * c * c, ui - b * xd
                        a1 = (-2.0 * p_m * l * thd * thd * s + 3.0 * p_m * g * s * c + 4.0 * fo) / den
                        b1 = (-3.0 * p_m * l * thd * thd * s * c + 6.0 * m_tot * g * s + 6.0 * fo * c) / (l * den)
                        xd2, th2, thd2 = xd + 0.5 * h * a1, th + 0.5 * h * thd, thd + 0.5 * h * b1
                        s, c = np.sin(th2), np.cos(th2)
                        den, fo = 4.0 * m_tot - 3.0 * p_m * c * c, ui - b * xd2
                        a2 = (-2.0 * p_m * l * thd2 * thd2 * s + 3.0 * p_m * g * s * c + 4.0 * fo) / den
                        b2 = (-3.0 * p_m * l * thd2 * thd2 * s * c + 6.0 * m_tot * g * s + 6.0 * fo * c) / (l * den)
                        xd3, th3, thd3 = xd + 0.5 * h * a2, th + 0.5 * h * thd2, thd + 0.5 * h * b2
                        s, c = np.sin(th3), np.cos(th3)
                        den, fo = 4.0 * m_tot - 3.0 * p_m * c * c, ui - b * xd3
                        a3 = (-2.0 * p_m * l * thd3 * thd3 * s + 3.0 * p_m * g * s * c + 4.0 * fo) / den
                        b3 = (-3.0 * p_m * l * thd3 * thd3 * s * c + 6.0 * m_tot * g * s + 6.0 * fo * c) / (l * den)
                        xd4, th4, thd4 = xd + h * a3, th + h * thd3, thd + h * b3
                        s, c = np.sin(th4), np.cos(th4)
                        den, fo = 4.0 * m_tot - 3.0 * p_m * c * c, ui - b * xd4
                        a4 = (-2.0 * p_m * l * thd4 * thd4 * s + 3.0 * p_m * g * s * c + 4.0 * fo) / den
                        b4 = (-3.0 * p_m * l * thd4 * thd4 * s * c + 6.0 * m_tot * g * s + 6.0 * fo * c) / (l * den)
                        x += (h / 6.0) * (xd + 2.0 * xd2 + 2.0 * xd3 + xd4)
                        th += (h / 6.0) * (thd + 2.0 * thd2 + 2.0 * thd3 + thd4)
                        xd += (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
                        thd += (h / 6.0) * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
                    out[t, i, 0], out[t, i, 1], out[t, i, 2], out[t, i, 3] = x, xd, th, thd

        _KERNEL = rk4_trajectory
    return _KERNEL


def rk4_trajectory_cpu(
    state0: np.ndarray,
    u: np.ndarray,
    params: Mapping[str, float | np.ndarray],
    dt: float = CONTROL_DT,
    substeps: int = 10,
    b: float = FRICTION,
    g: float = GRAVITY,
) -> np.ndarray:
    """``H`` control steps of every row: ``state0`` ``(N, 4)``, forces ``u`` ``(H, N)`` -> ``(H, N, 4)``
    (the states after each step), float64, as one compiled loop.

    Each of ``params``' values is one float for every row, or an ``(N,)`` array of each row's own
    (lockstep evaluation: every cell's rows plan with that cell's episode); a row's arithmetic is
    the same either way, so its numbers are too."""
    state0 = np.ascontiguousarray(state0, dtype=np.float64)
    u = np.ascontiguousarray(u, dtype=np.float64)
    out = np.empty((u.shape[0], *state0.shape))
    n = state0.shape[0]
    ls, p_ms, c_ms = (np.ascontiguousarray(np.broadcast_to(np.asarray(params[k], dtype=np.float64), (n,)))
                      for k in ("l", "p_m", "c_m"))
    _kernel()(state0, u, ls, p_ms, c_ms, float(dt), int(substeps), float(b), float(g), out)
    return out


class CartPoleDynamics:
    """The true model of one episode: ``trajectory(state0, actions)`` for ``(..., 4)`` float states.

    Holds the simulator's constants (force scale, sub-steps, friction, gravity: the
    environment's constructor arguments) and the episode's hidden parameters, which
    :meth:`set_params` changes.  ``backend``: ``cpu`` (the compiled loop; CPU tensors
    only), ``torch`` (any device) or ``auto`` (``cpu`` for CPU tensors).
    """

    def __init__(
        self,
        force_mag: float = 10.0,
        substeps: int = 10,
        friction: float = FRICTION,
        gravity: float = GRAVITY,
        dt: float = CONTROL_DT,
        backend: str = "auto",
    ) -> None:
        if backend not in ("auto", "cpu", "torch"):
            raise ValueError(f"backend must be auto, cpu or torch, got {backend!r}")
        self.force_mag, self.substeps, self.friction, self.gravity, self.dt = (
            float(force_mag), int(substeps), float(friction), float(gravity), float(dt))
        self.backend = backend
        self.params: dict[str, float] = {"l": 0.6, "p_m": 0.6, "c_m": 0.6}

    def set_params(self, params: Mapping[str, float]) -> None:
        self.params = {k: float(params[k]) for k in ("l", "p_m", "c_m")}

    def _on_cpu(self, x: torch.Tensor) -> bool:
        return self.backend == "cpu" or (self.backend == "auto" and x.device.type == "cpu")

    def trajectory(self, state0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``(..., 4)`` start states and ``(H, ..., 1)`` actions -> the ``(H + 1, ..., 4)`` states.

        Integrated in float64 over the whole horizon and returned in ``state0``'s dtype
        (what the planner scores), ``state0`` first.
        """
        return self._trajectory(state0, actions, self.params)

    def for_cells(self, cells: Sequence[Mapping[str, float]]) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        """:meth:`trajectory` for the rows of ``B`` lockstep cells, each on its own episode's parameters.

        The rows are laid out as the planner's lockstep rollout lays them (``MPCPlanner.plan_many``):
        ``state0`` is ``(E, M, 4)`` and each member's ``M`` rows are ``B`` equal cell-major blocks.
        """
        table = {k: np.array([float(c[k]) for c in cells]) for k in ("l", "p_m", "c_m")}

        def trajectory(state0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
            members, rows = state0.shape[0], state0.shape[1]
            if state0.dim() != 3 or rows % len(cells):
                raise ValueError(f"lockstep rows {tuple(state0.shape)} are not {len(cells)} equal cell blocks per member")
            cell = np.tile(np.repeat(np.arange(len(cells)), rows // len(cells)), members)
            if self._on_cpu(state0):
                params: Mapping[str, Any] = {k: v[cell] for k, v in table.items()}
            else:
                params = {k: torch.as_tensor(v[cell], dtype=torch.float64, device=state0.device) for k, v in table.items()}
            return self._trajectory(state0, actions, params)

        return trajectory

    def _trajectory(self, state0: torch.Tensor, actions: torch.Tensor, params: Mapping[str, Any]) -> torch.Tensor:
        shape, H = state0.shape, actions.shape[0]
        s0 = state0.reshape(-1, 4)
        u = self.force_mag * actions.reshape(H, -1).clamp(-1.0, 1.0)
        if self._on_cpu(state0):
            out = torch.from_numpy(rk4_trajectory_cpu(
                s0.detach().double().numpy(), u.detach().double().numpy(), params,
                self.dt, self.substeps, self.friction, self.gravity))
        else:
            s, steps = s0.double(), []
            for t in range(H):
                s = rk4_rows_torch(s, u[t].double(), params, self.dt, self.substeps, self.friction, self.gravity)
                steps.append(s)
            out = torch.stack(steps)
        return torch.cat([state0.reshape(1, *shape), out.to(state0.dtype).reshape(H, *shape)])
