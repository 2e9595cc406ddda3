"""The web dashboard: a static page at ``/`` and plotly.js from the installed plotly wheel.

plotly.js ships inside the ``plotly`` Python package (``package_data/plotly.min.js``),
so the page needs no CDN and works on a closed network.  The page's own files are in
``service/api/dashboard`` and are mounted at ``/dashboard`` by the app.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse

DASHBOARD_DIR = Path(__file__).resolve().parent.parent / "dashboard"
router = APIRouter(include_in_schema=False)


@lru_cache(maxsize=1)
def plotly_js() -> Path | None:
    """``plotly.min.js`` inside the installed plotly package, or None."""
    try:
        import plotly
    except ImportError:
        return None
    root = Path(plotly.__file__).resolve().parent
    candidate = root / "package_data" / "plotly.min.js"
    if candidate.is_file():
        return candidate
    return next(iter(sorted(root.rglob("plotly.min.js"))), None)


@router.get("/")
def index() -> FileResponse:
    return FileResponse(DASHBOARD_DIR / "index.html", media_type="text/html", headers={"Cache-Control": "no-cache"})


@router.get("/dashboard/vendor/plotly.min.js")
def plotly_bundle() -> FileResponse:
    path = plotly_js()
    if path is None:
        raise HTTPException(404, "plotly.min.js not found: install the 'plotly' Python package")
    return FileResponse(path, media_type="text/javascript", headers={"Cache-Control": "public, max-age=86400"})
