# CCTNet place-recognition service, CPU only. Build: docker build -t cctnet-service .
# Same install as CI (`make test`): pip upgrade, then the project itself with the PostgreSQL driver (the
# `postgres` extra, for CCTNET_DATABASE_URL); torch comes from the CPU wheel index.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu

WORKDIR /app
COPY pyproject.toml README.md ./
COPY model ./model
COPY service ./service
COPY sim ./sim
COPY bench ./bench
# DL3013 reads ".[postgres]" as an unpinned package; it is this project, whose pins are in pyproject.toml.
# hadolint ignore=DL3013
RUN python -m pip install --no-cache-dir --upgrade "pip==26.3" \
    && python -m pip install --no-cache-dir ".[postgres]"

RUN useradd --create-home --uid 10001 cctnet \
    && mkdir -p /data \
    && chown cctnet:cctnet /data
USER 10001

# The checkpoint shipped in model/weights/ is installed as package data and loaded by default.
# Two glibc heap arenas: under 16-client load this halved the RSS drift and lowered the level by ~150 MiB
# (docs/reliability.md, runs H / I). A fixed mmap threshold (glibc's initial 128 KiB, which it otherwise
# raises up to 32 MiB as large blocks are freed): blocks from 128 KiB up are mapped on their own and go
# back to the kernel when freed; 30 minutes at 16 clients kept the RSS floor at 520-596 MiB instead of
# 802-1212 MiB after the first minute (docs/reliability.md, runs M / O).
ENV CCTNET_HOST=0.0.0.0 \
    CCTNET_PORT=8000 \
    CCTNET_DATA_DIR=/data \
    MALLOC_ARENA_MAX=2 \
    MALLOC_MMAP_THRESHOLD_=131072
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status != 200)"]
CMD ["cctnet", "serve"]
