# One image, two services (see compose.yaml): the plant and the companion.
# Not buildable on the development machines (no Docker engine there); kept correct by reading.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
# gcc lets CasADi compile its generated code at run time (it falls back to its interpreter without it).
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md ./
COPY flightcore ./flightcore
COPY plant ./plant
COPY companion ./companion
COPY mpcflight ./mpcflight
COPY missions ./missions
RUN pip install .

RUN useradd --create-home flyer && mkdir -p /app/logs && chown flyer /app/logs
USER flyer
VOLUME ["/app/logs"]
CMD ["mpcflight-plant"]
