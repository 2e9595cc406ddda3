"""What a spec may name, with how the results draw it: one answer for the CLI, the dashboard
and a researcher's own scripts, so none of them keeps a copy of the method list or the palette."""

from __future__ import annotations

from fastapi import APIRouter

from casrl.run import PHASES
from service.api.schemas import CatalogOut, MethodOut
from service.experiments.spec import known_envs
from service.results.palette import ORDER, PALETTE, method_colors

router = APIRouter(tags=["catalog"])


@router.get("/methods", response_model=CatalogOut)
def catalog() -> CatalogOut:
    """Methods (each with its figure colour), environments, phases, and the palette's rule for a
    method this version does not know (one in an imported experiment, say)."""
    return CatalogOut(
        methods=[MethodOut(name=m, color=c) for m, c in method_colors().items()],
        envs=known_envs(),
        phases=list(PHASES),
        order=list(ORDER),
        palette=list(PALETTE),
    )
