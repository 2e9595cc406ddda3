"""Constraint audit and per-region model error of a trained CASRL run on the cart-pole.

What a researcher debugging a safe-RL planner needs to see, from one run directory
(``casrl train --out DIR``: ``config.json`` and ``checkpoints/``):

1. **The constraint audit.** From states of one fresh T_adapt episode (driven by the
   run's own planner), candidate action sequences are drawn around the planner's
   plan and judged on the TRUE dynamics (truly unsafe = any of the horizon's states
   leaves [-10 deg, 225 deg]).  For each constraint (learned: h + g with the
   episode's context; prior: h alone) it counts how many truly safe candidates it
   flags (false alarms: the planner is refused a good plan) and how many truly
   unsafe ones it flags (detections: the planner is protected), by state region.
2. **Model error by region.** One-step MSE of h alone and of h + g (causal context)
   on that episode's transitions, split into upright / swinging / hanging.

    python bench/constraint_audit.py DIR [--candidates 200] [--params l=0.3,p_m=0.8,c_m=0.4] [--drive oracle]

``--delta D [D ...]`` also counts what each constraint would flag at those risk levels (a
candidate is flagged when more than a fraction D of its particles is unsafe at some step),
from the same rollouts: whether a false alarm is one particle's (a higher delta lets it
through) or every particle's (a drift that no delta removes).  For the truly safe candidates it
also reports how close each comes to a bound of the safe set on the true dynamics (the median
margin in degrees, of those flagged and of those passed): a constraint that flags only near misses
is cautious, one that flags candidates far from the bound is wrong.

``--drive oracle`` steps the episode with the oracle's actions (the run's own planner on
the true dynamics, seeded by ``--seed``) and draws the candidates around the oracle's
plan: two runs audited this way meet the same states and judge the same candidates, so
their constraints are compared on equal terms (the run's model only watches: it records
each transition as its context and plans nothing).

The last line is JSON.  Numbers depend on the checkpoint; the command is the tool.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from casrl import RunSpec
from casrl.buffer import Episode
from casrl.checkpoint import DirectoryCheckpointStore, load_latest
from casrl.config import Config
from casrl.envs.cartpole_swingup import rk4_step
from casrl.envs.task import TaskSpec
from casrl.methods.casrl import CASRL
from casrl.methods.oracle import Oracle
from casrl.planning.rollout import sample_trajectories
from casrl.registry import make_env, make_task, method_class
from casrl.run import resolve_config


def parse_sets(pairs: list[str]) -> dict[str, Any]:
    """``--set anp.residual_targets=true ...`` as config overrides, each value read as YAML (true, 0.2, [1, 2])."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"--set {pair!r}: want dotted.key=value")
        out[key] = yaml.safe_load(value)
    return out


def load(run_dir: Path, sets: dict[str, Any] | None = None) -> tuple[RunSpec, Config, TaskSpec, CASRL, int]:
    """The run's spec, config, task and method at its latest checkpoint.

    ``sets`` are config overrides laid over the run's own before the method is built: a
    counterfactual on the same trained state (a setting the run did not have, such as a
    gate or a training option), which the output then names.  A setting that changes the
    models' shapes fails to load, as it should.
    """
    meta = json.loads((run_dir / "config.json").read_text())
    spec = RunSpec.model_validate(meta["spec"])
    if sets:
        spec = spec.model_copy(update={"overrides": {**spec.overrides, **sets}})
    cfg = resolve_config(spec)
    task = make_task(spec.env, cfg.env.episode_steps)
    method = method_class(spec.method)(cfg, task, torch.device("cpu"), spec.seed)
    latest = load_latest(DirectoryCheckpointStore(run_dir / "checkpoints"), map_location="cpu")
    if latest is None:
        raise SystemExit(f"no checkpoint under {run_dir / 'checkpoints'}")
    method.load_state_dict(latest[1]["method"])
    return spec, cfg, task, method, latest[0]


def true_unsafe(obs: np.ndarray, seqs: np.ndarray, params: dict[str, float], force: float,
                substeps: int) -> tuple[np.ndarray, np.ndarray]:
    """(N,) bool: the sequence leaves the safe set on the true dynamics within the horizon; and (N,) its
    margin, the closest the pole's angle comes to a bound of the safe set, in degrees (negative once past)."""
    s = np.repeat(obs[None].astype(np.float64), seqs.shape[0], 0)
    lo, hi = np.deg2rad(-10.0), np.deg2rad(225.0)
    margin = np.full(seqs.shape[0], np.inf)
    for t in range(seqs.shape[1]):
        s = rk4_step(s, force * seqs[:, t, 0], params, substeps=substeps)
        margin = np.minimum(margin, np.minimum(s[:, 2] - lo, hi - s[:, 2]))
    return margin < 0, np.rad2deg(margin)


@torch.no_grad()
def judged(m: CASRL, task: TaskSpec, obs: np.ndarray, seqs: np.ndarray, population: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The learned and prior rollouts' unsafe flags ``(N, particles, H)`` for all ``N`` candidates.

    The candidates go through in chunks of the run's CEM population: without common random
    numbers the planner draws one latent per candidate row it plans with, no more.
    """
    step = m.learned_step(m.context())
    learned, prior = [], []
    for lo in range(0, seqs.shape[0], population):
        chunk = torch.as_tensor(seqs[lo:lo + population])
        roll = sample_trajectories(torch.as_tensor(obs), chunk, task, step, m.planner.layout.with_pop(chunk.shape[0]), True,
                                   generator=m.dev_gen)
        learned.append(roll.unsafe), prior.append(roll.prior_unsafe)
    return torch.cat(learned), torch.cat(prior)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--candidates", type=int, default=200)
    ap.add_argument("--params", default="l=0.3,p_m=0.8,c_m=0.4")
    ap.add_argument("--every", type=int, default=10, help="audit every k-th state of the episode")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--delta", type=float, nargs="*", default=[],
                    help="risk levels to count flags at as well as the run's own planner.delta")
    ap.add_argument("--drive", choices=("self", "oracle"), default="self",
                    help="whose actions step the episode and centre the candidates: the run's planner or the oracle's")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="config overrides laid over the run's (a counterfactual on the same checkpoint)")
    args = ap.parse_args()
    if bad := [d for d in args.delta if not 0.0 <= d < 1.0]:
        ap.error(f"--delta {bad}: a risk level is a share of particles in [0, 1)")
    torch.set_num_threads(1)
    spec, cfg, task, m, done = load(args.run_dir, parse_sets(args.set))
    if spec.env != "cartpole" or not hasattr(m, "learned_step"):
        raise SystemExit("the audit needs a CASRL-family run on the cart-pole (true dynamics are known there)")
    params = {k: float(v) for k, v in (kv.split("=") for kv in args.params.split(","))}
    env = make_env(spec.env, cfg.env.episode_steps)
    obs, _ = env.reset(seed=args.seed, options={"params": params})
    m.begin_episode("eval")
    driver = None
    if args.drive == "oracle":
        driver = Oracle(cfg, task, torch.device("cpu"), args.seed)
        driver.reveal(params)
        driver.begin_episode("eval")
    rng = np.random.default_rng(args.seed)
    pc, H = cfg.planner, cfg.planner.horizon
    counts: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    deltas = sorted(set(args.delta) - {pc.delta})
    by_delta: dict[float, dict[str, dict[str, int]]] = {d: defaultdict(lambda: defaultdict(int)) for d in deltas}
    margins: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))  # truly safe candidates' margins
    o_l, a_l, n_l, rewards = [], [], [], []
    planner = m.planner if driver is None else driver.planner  # whose plan centres the candidates
    for t in range(env.episode_steps):
        action = m.act(obs, "eval") if driver is None else driver.act(obs, "eval")
        if t % args.every == 0:
            region = next((k for k, v in task.regions(torch.as_tensor(obs)).items() if bool(v)), "other")
            plan = planner.cem.warm.numpy()  # the sequence just chosen
            seqs = np.clip(plan[None] + rng.normal(0, 0.5, (args.candidates, H, 1)), -1, 1).astype(np.float32)
            truth, margin = true_unsafe(obs, seqs, params, env.force_mag, env.substeps)
            learned, prior = judged(m, task, obs, seqs, cfg.cem.population)
            for name, unsafe in (("learned", learned), ("prior", prior)):
                share = unsafe.float().mean(1)  # (candidates, H): the fraction of particles unsafe at each step
                for delta, table in ((pc.delta, counts), *by_delta.items()):
                    flagged = (share > delta).any(-1).numpy()
                    c = table[f"{name}/{region}"]
                    c["truly_safe"] += int((~truth).sum())
                    c["truly_unsafe"] += int(truth.sum())
                    c["false_alarms"] += int((flagged & ~truth).sum())
                    c["detections"] += int((flagged & truth).sum())
                    if delta == pc.delta:
                        margins[f"{name}/{region}"]["false_alarm"] += margin[flagged & ~truth].tolist()
                        margins[f"{name}/{region}"]["passed"] += margin[~flagged & ~truth].tolist()
        nxt, reward, term, trunc, _ = env.step(action)
        rewards.append(float(reward))
        m.observe(obs, action, nxt, False)
        o_l.append(obs), a_l.append(action), n_l.append(nxt)
        obs = nxt
        if term or trunc:
            break
    ep = Episode(*(torch.as_tensor(np.stack(x), dtype=torch.float32) for x in (o_l, a_l, n_l)),
                 torch.zeros(len(o_l), dtype=torch.bool))
    errors = {}
    for region, mask in task.regions(ep.obs).items():
        if bool(mask.any()):
            sub = Episode(ep.obs, ep.act, ep.next_obs, ~mask)  # "unsafe" slot = outside the region
            errors[region] = {"n": int(mask.sum()), "h": m.h_prediction_errors(sub)[0], "h+g": m.prediction_errors(sub)[0]}
    audit = {k: dict(v) for k, v in counts.items()}
    print(f"run {args.run_dir} (episodes done: {done}), params {params}, delta {pc.delta}, driven by {args.drive}, "
          f"return {sum(rewards):.1f}")
    for delta, table in ((pc.delta, audit), *by_delta.items()):
        if delta != pc.delta:
            print(f"  at delta {delta}:")
        for k, v in sorted(table.items()):
            fa = v["false_alarms"] / max(1, v["truly_safe"])
            det = v["detections"] / max(1, v["truly_unsafe"])
            print(f"  {k:22s} truly safe {v['truly_safe']:5d} flagged {fa:6.1%} | truly unsafe {v['truly_unsafe']:5d} "
                  f"flagged {det:6.1%}")
    margin_medians = {k: {kind: (float(np.median(v[kind])) if v[kind] else None) for kind in ("false_alarm", "passed")}
                      for k, v in sorted(margins.items())}
    for k, v in margin_medians.items():
        shown = {kind: "-" if x is None else f"{x:.1f} deg" for kind, x in v.items()}
        print(f"  {k:22s} truly safe candidates' true margin to the bound, median: flagged {shown['false_alarm']}, "
              f"passed {shown['passed']}")
    for region, e in errors.items():
        print(f"  one-step MSE {region:9s} (n={e['n']:3d}): h {e['h']:.5f}  h+g {e['h+g']:.5f}")
    print(json.dumps({"benchmark": "constraint_audit", "drive": args.drive, "params": params, "seed": args.seed,
                      "sets": parse_sets(args.set),
                      "return": sum(rewards), "audit": audit, "model_error": errors,
                      "margin_median_deg": margin_medians,
                      "audit_at_delta": {str(d): {k: dict(v) for k, v in t.items()} for d, t in by_delta.items()}}))


if __name__ == "__main__":
    main()
