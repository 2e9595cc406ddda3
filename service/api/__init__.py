"""The HTTP API: the FastAPI app (``app``), its routes, response schemas and the dashboard.

It serves ``service.experiments`` and ``service.results`` over ``service.core``.
"""
