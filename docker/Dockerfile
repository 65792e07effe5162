# One image for both roles: the API (`procab serve`) and the training worker (`procab worker`).

# The map page's front-end libraries, from the npm registry at build time (nothing is fetched at run time).
FROM node:20-slim AS web
WORKDIR /web
COPY app/web/package.json app/web/package-lock.json ./
RUN npm ci --ignore-scripts --no-audit --no-fund --loglevel=error

FROM python:3.11-slim AS base

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PROCAB_DATA_DIR=/var/lib/procab

# libexpat/zlib/bz2 come with the osmium wheel; build tools are only needed if a wheel is missing.
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /srv/procab
COPY pyproject.toml README.md ./
COPY app ./app
COPY models ./models
COPY migrations ./migrations
COPY alembic.ini ./
COPY docker/entrypoint.sh /usr/local/bin/procab-entrypoint
COPY --from=web /web/node_modules ./app/web/node_modules
RUN python -m app.web.build && rm -rf app/web/node_modules \
    && pip install -e . \
    && apt-get purge -y build-essential && apt-get autoremove -y \
    && useradd --system --home-dir /var/lib/procab --create-home procab

USER procab
VOLUME ["/var/lib/procab"]
EXPOSE 8000

# An editable install keeps app/, models/ and migrations/ side by side, as procab expects. With no command the
# container builds the demo once and serves it on 0.0.0.0:8000; any command is procab's (docker/entrypoint.sh).
ENTRYPOINT ["procab-entrypoint"]
CMD []
