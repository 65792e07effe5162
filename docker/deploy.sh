#!/bin/sh
# procab on your own city with Docker Compose and PostgreSQL, in one go:
#   docker/deploy.sh CITY.osm.pbf [NAME]
# starts the database, migrates it, imports the map as network NAME (default: city), creates an admin key
# (printed once: keep it), then starts the API on port 8000 and a training worker, and waits until the API
# is ready. Import trips and train afterwards with the same key (README: "Deploying on your own city").
# PROCAB_COMPOSE overrides the compose command (default: docker compose with docker/compose.yml).
set -eu
here=$(cd "$(dirname "$0")" && pwd)
compose=${PROCAB_COMPOSE:-docker compose -f $here/compose.yml}
if [ "$#" -lt 1 ] || [ ! -f "$1" ]; then
    echo "error: usage: docker/deploy.sh CITY.osm.pbf [NAME] (an OpenStreetMap extract: .osm.pbf, .osm, .osm.gz)" >&2
    exit 2
fi
folder=$(cd "$(dirname "$1")" && pwd)
file=$(basename "$1")
name=${2:-city}

echo "[1/5] the database"
$compose up -d --wait db
echo "[2/5] its migration"
$compose run --rm migrate
echo "[3/5] the network $name from $file"
$compose run --rm -v "$folder:/import:ro" api network import "/import/$file" --name "$name"
echo "[4/5] an admin key (shown once)"
$compose run --rm api keys create --role admin --name deploy-admin
echo "[5/5] the API and a worker"
$compose up -d --wait api worker
echo "procab serves $name at http://127.0.0.1:8000 (API docs: /docs, map: /map)"
