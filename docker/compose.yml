# PostgreSQL + migrations + the API + a training worker, all from one image (docker/entrypoint.sh).
#   docker/deploy.sh city.osm.pbf city                      # all of the steps below, in order, for your map
#   docker compose up -d                                    # the database, its migration, the API and a worker
#   docker compose run --rm api keys create --role admin    # an API key (printed once)
#   docker compose run --rm -v "$PWD/city.osm.pbf:/in.osm.pbf:ro" api network import /in.osm.pbf --name city
#   docker compose run --rm api demo                        # or: the embedded demo city, its trips and training
name: procab

x-procab: &procab
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: procab:latest
  environment:
    PROCAB_DATABASE_URL: postgresql+psycopg://procab:procab@db:5432/procab
    PROCAB_DATA_DIR: /var/lib/procab
  volumes:
    - procab-data:/var/lib/procab
  depends_on:
    db:
      condition: service_healthy

services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: procab
      POSTGRES_PASSWORD: procab
      POSTGRES_DB: procab
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U procab -d procab"]
      interval: 5s
      timeout: 3s
      retries: 10

  migrate:
    <<: *procab
    command: ["db", "upgrade"]
    restart: "no"

  api:
    <<: *procab
    depends_on: &after-migrations
      db:
        condition: service_healthy
      migrate:
        condition: service_completed_successfully
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "8000:8000"
    healthcheck:  # ready once its networks are servable (docker compose up --wait waits for it)
      test: ["CMD", "python", "-c", "import urllib.request as r; r.urlopen('http://127.0.0.1:8000/readyz', timeout=3)"]
      interval: 5s
      timeout: 5s
      retries: 60
      start_period: 10s

  worker:
    <<: *procab
    command: ["worker"]
    depends_on: *after-migrations

volumes:
  procab-data:
  postgres-data:
