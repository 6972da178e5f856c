# fibredem: API + Celery workers on Redis, catalog on PostgreSQL, results on a shared volume.
#   docker compose up --build            # API on http://localhost:8000 (OpenAPI at /docs)
#   docker compose up --scale worker=4   # more workers: one job each on 2 threads, so at most cores / 2
#   docker compose exec api fibredem user add alice   # prints an API token
x-fibredem: &fibredem
  build: .
  image: fibredem:latest
  environment:
    FIBREDEM_BROKER_URL: redis://redis:6379/0
    FIBREDEM_DATABASE_URL: postgresql+psycopg2://fibredem:fibredem@postgres:5432/fibredem
    FIBREDEM_DATA_DIR: /data
    FIBREDEM_NUMBA_THREADS: "2"
  volumes:
    - results:/data
  depends_on:
    redis:
      condition: service_healthy
    postgres:
      condition: service_healthy

services:
  redis:
    image: redis:7
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      retries: 10
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: fibredem
      POSTGRES_PASSWORD: fibredem
      POSTGRES_DB: fibredem
    volumes:
      - catalog:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U fibredem"]
      interval: 5s
      retries: 10
  api:
    <<: *fibredem
    command: ["fibredem", "serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "8000:8000"
  worker:
    <<: *fibredem
    command: ["fibredem", "worker", "--concurrency", "1"]
    # On stop a worker checkpoints its job at the next increment (FIBREDEM_SUSPEND_GRACE_S, 30 s) and
    # queues it again; give it that long before the SIGKILL.
    stop_grace_period: 60s

volumes:
  results:
  catalog:
