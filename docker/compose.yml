# PostgreSQL + the API + a training worker, all from one image.
# The `serve` and `worker` commands arrive with the HTTP API and database work; until then use
# `docker compose run --rm api demo` to build the demo network into the data volume.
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

  api:
    <<: *procab
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "8000:8000"

  worker:
    <<: *procab
    command: ["worker"]

volumes:
  procab-data:
  postgres-data:
