# One image for every service process: api, workers (one Deployment per stage queue), beat and
# the migrate job; the command picks the role (`megovista serve | worker -Q ... | beat | db upgrade`).
FROM python:3.11-slim-bookworm

# A CPU-only image: pass a CPU wheel index for torch, e.g. --build-arg PIP_EXTRA_INDEX_URL=...
ARG PIP_EXTRA_INDEX_URL=""
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    PIP_EXTRA_INDEX_URL=${PIP_EXTRA_INDEX_URL} \
    MEGOVISTA_WORK_DIR=/var/lib/megovista/work MEGOVISTA_MIGRATIONS_DIR=/app/migrations
# OpenCV (opencv-contrib-python) and MediaPipe need glib and libGL at import time.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libglib2.0-0 libgl1 libgomp1 \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
# Dependencies first (cached while only the code changes); versions are pinned in pyproject.toml.
COPY pyproject.toml README.md ./
RUN mkdir -p megovista_core services workers && touch megovista_core/__init__.py services/__init__.py workers/__init__.py \
 && pip install ".[service,detect,export]" && pip install --no-deps projectaria-tools==2.3.0 \
 && pip uninstall -y megovista
COPY megovista_core ./megovista_core
COPY services ./services
COPY workers ./workers
COPY migrations ./migrations
COPY alembic.ini ./
RUN pip install --no-deps . \
 && useradd --system --uid 10001 --home /var/lib/megovista megovista \
 && mkdir -p /var/lib/megovista/work && chown -R megovista /var/lib/megovista
USER megovista
EXPOSE 8000
ENTRYPOINT ["megovista"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000"]
