# UltraHiT Console: the simulated robot, REST API, operator page and viser 3-D console.
# Build: docker compose build   Run: ULTRAHIT_TOKEN=... docker compose up
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MALLOC_ARENA_MAX=2

# Runtime libraries of the wheels (MuJoCo, OpenCV-headless, Pinocchio); no compiler needed.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libglib2.0-0 libgomp1 libgl1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# Dependencies first (cached while only the code changes).
COPY pyproject.toml README.md ./
COPY ultrahit/__init__.py ultrahit/__init__.py
RUN mkdir -p server && touch server/__init__.py \
    && pip install --upgrade pip \
    && pip install -e '.[cluster]'
# Then the code; the operator page is served from /app/web_static.
COPY ultrahit ultrahit
COPY server server
COPY web_static web_static
COPY docs docs
# The shipped default model (the console's autonomous policy `ultrahit` loads it).
COPY models models
# The simulator's numba kernels are compiled into the image's cache at build time (`ultrahit
# warm`), so the console does not compile them itself (~5 s and ~50 MB it would keep); a
# smoke-test scan then checks the image runs one.
ENV NUMBA_CACHE_DIR=/app/.numba_cache
RUN pip install -e '.[cluster]' --no-deps \
    && ultrahit warm \
    && ultrahit export-onnx models/ultrahit-cpu \
    && ultrahit scan --policy rule-based --subject standard --out /tmp/smoke_scan.png && rm /tmp/smoke_scan.png \
    && useradd --create-home --uid 1000 ultrahit \
    && mkdir -p /data/datasets /data/checkpoints \
    && chown -R ultrahit:ultrahit /data /app/.numba_cache
USER ultrahit

EXPOSE 8000 8080
# Container-internal bind address is 0.0.0.0; docker-compose.yml publishes the ports on the
# host's loopback only. The token comes from ULTRAHIT_TOKEN (generated and logged if unset).
CMD ["ultrahit", "serve", "--host", "0.0.0.0", "--port", "8000", "--viser-port", "8080", \
     "--dataset", "/data/datasets/console"]
