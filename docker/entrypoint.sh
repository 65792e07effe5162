#!/bin/sh
# The image's entrypoint. With no command: the embedded demo, built once into the data directory (skipped
# when PROCAB_DEMO=0, e.g. a deployment whose networks are imported), then the API on PROCAB_HOST:PROCAB_PORT.
# Any other command is procab's own: `serve`, `worker`, `db upgrade`, `keys create`, `network import`, …
set -eu
: "${PROCAB_DATA_DIR:=/var/lib/procab}"
export PROCAB_DATA_DIR
host="${PROCAB_HOST:-0.0.0.0}"
port="${PROCAB_PORT:-8000}"
if [ "$#" -gt 0 ]; then
    exec procab "$@"
fi
if [ "${PROCAB_DEMO:-1}" != "0" ] && [ ! -f "$PROCAB_DATA_DIR/.demo-built" ]; then
    mkdir -p "$PROCAB_DATA_DIR"
    procab demo --host "$host" --port "$port"
    touch "$PROCAB_DATA_DIR/.demo-built"
fi
exec procab serve --host "$host" --port "$port"
