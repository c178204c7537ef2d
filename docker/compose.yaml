# The scale-out shape (DESIGN.md §2): server, CPU worker, GPU worker, PostgreSQL, Redis, a shared data volume.
#   docker compose -f docker/compose.yaml up -d

x-env: &env
  PHOTOFIELD_DATA_DIR: /data
  PHOTOFIELD_DATABASE_URL: postgresql+psycopg://photofield:photofield@postgres:5432/photofield
  PHOTOFIELD_QUEUE_URL: redis://redis:6379/0

services:
  postgres:
    image: postgres:16-bookworm
    environment:
      POSTGRES_USER: photofield
      POSTGRES_PASSWORD: photofield
      POSTGRES_DB: photofield
    volumes: [pgdata:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U photofield -d photofield"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  redis:
    image: redis:7-bookworm
    command: ["redis-server", "--appendonly", "yes"]
    volumes: [redisdata:/data]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  server:
    build: {context: .., dockerfile: docker/Dockerfile}
    image: photofield:latest
    command: ["photofield", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
    environment: *env
    ports: ["8000:8000"]
    volumes: [data:/data]
    depends_on:
      postgres: {condition: service_healthy}
      redis: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/readyz"]
      interval: 10s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  worker-cpu:
    image: photofield:latest
    command: ["photofield", "worker", "--pool", "cpu", "--concurrency", "1"]
    environment: *env
    volumes: [data:/data]
    depends_on:
      server: {condition: service_healthy}
    restart: unless-stopped

  worker-gpu:
    build: {context: .., dockerfile: docker/Dockerfile.gpu}
    image: photofield-gpu:latest
    command: ["photofield", "worker", "--pool", "gpu", "--concurrency", "1"]
    environment:
      <<: *env
      PHOTOFIELD_DEVICE: cuda
    volumes: [data:/data]
    depends_on:
      server: {condition: service_healthy}
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    restart: unless-stopped

volumes:
  data:
  pgdata:
  redisdata:
