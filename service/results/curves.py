"""Learning curves: per method, on the common episode axis, n, mean, std and a 95% band."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from service.results.aggregate import CI_KIND, band, complete_through, seed_matrix, tolist
from service.results.cache import MetricCache
from service.results.ceiling import CEILING_METRICS, FEASIBLE_MIN
from service.results.jobs import Group, check_phase, job_groups, job_detail, planned_adapt_episodes, read_columns, column_rows, used_jobs


def curves(
    session: Session,
    cache: MetricCache,
    experiment_id: str,
    metric: str = "return",
    phase: str = "adapt",
    env: str | None = None,
    method: str | None = None,
    include: str = "all",
    feasible_min: float = FEASIBLE_MIN,
) -> dict[str, Any]:
    """Per method, on the common episode axis 0..max: n, mean, std and the 95% t band.

    A ceiling metric (``normalized_return``, ``regret``, ...) counts per method the
    episodes it left out as infeasible or unpaired (``ceiling``)."""
    check_phase(phase)
    jobs, snap = read_columns(session, cache, experiment_id, [(phase, metric)], feasible_min)
    counts = snap.ceiling.get(phase) if metric in CEILING_METRICS else None
    groups = job_groups(jobs, env, method, include)
    view = snap.columns[(phase, metric)]
    selected = [(g, used_jobs(g, include)) for g in groups]
    parts = [(g, used, *column_rows(view, snap, used)) for g, used in selected]
    last = max((int(v.episode.max()) for *_, v in parts if len(v.episode)), default=-1)
    planned = max((planned_adapt_episodes(j) for j in jobs), default=0) if phase == "adapt" else None
    width = last + 1
    methods, notes = [], []
    for group, used, rows, v in parts:
        m = seed_matrix(rows, v.episode, v.value, (len(used), width))
        b = band(m)
        with_data = sorted({int(r) for r in rows})
        details = [job_detail(j, v.episode[rows == r]) for r, j in enumerate(used)]
        status = group.status_counts()
        # its own budget (PCPO's 200 beside 20): figures draw a far longer one as its converged value
        own = max((planned_adapt_episodes(j) for j in group.jobs), default=0) if phase == "adapt" else 0
        methods.append(
            {
                "env": group.env,
                "method": group.method,
                "label": group.label,
                "episodes": list(range(width)),
                "n": b.n.tolist(),
                "mean": tolist(b.mean),
                "std": tolist(b.std),
                "ci_low": tolist(b.ci_low),
                "ci_high": tolist(b.ci_high),
                "seeds": len(group.jobs),
                "seeds_used": len(used),
                "seeds_with_data": len(with_data),
                "complete_through": complete_through(b.n, len(with_data)),
                "planned_episodes": own or None,
                "status": status,
                "jobs": details,
                **({"ceiling": counts.of([snap.job_index[j.id] for j in used if j.id in snap.job_index])}
                   if counts is not None else {}),
            }
        )
        notes += _notes(group, details, include)
        if counts is not None and metric != "oracle_return":
            c = methods[-1]["ceiling"]
            if c["infeasible"] or c["unpaired"]:
                notes.append(f"{group.method}: {metric} leaves out {c['infeasible']} infeasible episode(s) "
                             f"(oracle return < {feasible_min:g}) and {c['unpaired']} with no oracle episode")
    return {
        "experiment_id": experiment_id,
        "metric": metric,
        "phase": phase,
        "include": include,
        "episodes": list(range(width)),
        "planned_episodes": planned,
        "ci": CI_KIND,
        **({"feasible_min": feasible_min} if counts is not None else {}),
        "seq": snap.seq,
        "methods": methods,
        "notes": notes,
    }


def _notes(group: Group, details: list[dict[str, Any]], include: str) -> list[str]:
    out = []
    longest = max((d["episodes"] for d in details), default=0)
    for d in details:
        if d["status"] == "running":
            out.append(f"{group.method}: seed {d['seed']} is running ({d['episodes']} episodes so far)")
        elif d["status"] in ("failed", "cancelled"):
            reason = f": {d['error'].splitlines()[0][:120]}" if d.get("error") else ""
            out.append(f"{group.method}: seed {d['seed']} {d['status']} after {d['episodes']} episodes{reason}")
        elif d["episodes"] < longest:
            out.append(f"{group.method}: seed {d['seed']} has {d['episodes']} of {longest} episodes")
    left_out = [j for j in group.jobs if include == "finished" and j.status != "finished"]
    if left_out:
        out.append(f"{group.method}: {len(left_out)} unfinished job(s) left out (include=finished)")
    queued = sum(j.status == "queued" for j in group.jobs)
    if queued:
        out.append(f"{group.method}: {queued} job(s) still queued")
    return out
