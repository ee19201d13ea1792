"""The REST API (FastAPI): uploads, episode state, labels, QC, dashboard, health and metrics."""

from services.api.app import create_app

__all__ = ["create_app"]
