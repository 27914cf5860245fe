# The study service: `docker build -t protocomm .` then
#   docker run -p 8000:8000 -v protocomm-data:/data -e PROTOCOMM_ADMIN_TOKEN=... protocomm
# CIFAR-10 goes into the data volume once: docker run -v protocomm-data:/data -v $PWD/cifar:/in \
#   protocomm protocomm data import /in/cifar-10-python.tar.gz
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    HF_HUB_OFFLINE=1 \
    TRANSFORMERS_OFFLINE=1 \
    PROTOCOMM_DATA_DIR=/data \
    PROTOCOMM_MODELS_DIR=/srv/protocomm/models \
    PROTOCOMM_TEMPLATES_DIR=/srv/protocomm/templates \
    PROTOCOMM_STATIC_DIR=/srv/protocomm/static

WORKDIR /srv/protocomm
COPY pyproject.toml README.md alembic.ini ./
COPY agents ./agents
COPY app ./app
# torch's CPU build: the CPU index's 2.13.0+cpu sorts above PyPI's 2.13.0 (the CUDA build on
# Linux, several GB, which the service would not use). `--build-arg TORCH_INDEX=` takes PyPI's.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN pip install ${TORCH_INDEX:+--extra-index-url "$TORCH_INDEX"} . \
    && useradd --create-home --uid 10001 protocomm \
    && mkdir -p /data && chown protocomm /data
COPY templates ./templates
COPY static ./static
# The committed trained artifacts: features, language PCA, teams.
COPY models ./models

USER protocomm
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4)"
# uvicorn faces clients directly here: `protocomm serve` closes slow and broken ones by the
# PROTOCOMM_HEADER_TIMEOUT_S (10), PROTOCOMM_BODY_TIMEOUT_S (30), PROTOCOMM_KEEP_ALIVE_TIMEOUT_S
# (5), PROTOCOMM_SEND_TIMEOUT_S (30) and PROTOCOMM_MAX_CONNECTIONS (500 per worker) settings;
# change them with `docker run -e`.
CMD ["protocomm", "serve", "--host", "0.0.0.0", "--port", "8000"]
