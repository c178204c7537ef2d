# Photofield server + CPU worker. Build from the repository root:
#   docker build -f docker/Dockerfile -t photofield .
# syntax=docker/dockerfile:1

FROM node:20-bookworm-slim AS web
WORKDIR /src/web
COPY web/package.json web/package-lock.json ./
RUN npm ci --no-audit --no-fund
COPY api-spec/ /src/api-spec/
COPY web/ ./
RUN npm run build

FROM python:3.11-slim-bookworm AS app
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 OMP_WAIT_POLICY=PASSIVE \
    PHOTOFIELD_DATA_DIR=/data PIP_NO_CACHE_DIR=1
# g++ builds the native CPU kernels (torch C++ extensions) at first use; libgomp runs them.
RUN apt-get update \
    && apt-get install -y --no-install-recommends g++=4:12.2.0-3 libgomp1=12.2.0-14+deb12u1 curl=7.88.1-10+deb12u13 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml uv.lock README.md ./
# The lock pins torch to a local CPU wheel on our build machines; here the same version comes from
# PyTorch's CPU index and everything else exactly as locked.
RUN pip install uv==0.13.14 \
    && pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu \
    && uv export --frozen --no-dev --no-hashes --no-emit-project --no-emit-package torch -o /tmp/req.txt \
    && pip install -r /tmp/req.txt
COPY worker/ worker/
COPY server/ server/
COPY api-spec/ api-spec/
COPY --from=web /src/web/dist web/dist
RUN pip install --no-deps . && useradd --create-home --uid 1000 photofield && mkdir -p /data \
    && chown photofield /data
USER 1000
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --retries=5 CMD ["curl", "-fsS", "http://127.0.0.1:8000/healthz"]
CMD ["photofield", "serve", "--host", "0.0.0.0", "--port", "8000"]
