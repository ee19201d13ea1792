"""The Celery worker fleet: one queue per stage, thin tasks around :mod:`services.executor`."""
