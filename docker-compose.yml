# Two deployments, one per profile (they both publish port 8000: run one at a time).
#
#   docker compose --profile single up --build     one process, the embedded SQLite store in a named volume
#   docker compose --profile replicas up --build   PostgreSQL, two service replicas, nginx in front on :8000
#
# Auth is on. Create the first admin key with
#   single:   docker compose exec cctnet cctnet create-key --role admin --data-dir /data
#   replicas: docker compose exec cctnet-a cctnet create-key --role admin   (the key works on both replicas)
# Replicas share maps, keyframes and keys through PostgreSQL and keep their FAISS indexes in step through the
# database's change feed (README "Several replicas on PostgreSQL").

x-cctnet-replica: &replica
  build: .
  image: cctnet-service:latest
  profiles: ["replicas"]
  environment: &replica-env
    CCTNET_HOST: 0.0.0.0
    CCTNET_DATABASE_URL: postgresql://cctnet:${CCTNET_DB_PASSWORD:-cctnet}@postgres:5432/cctnet
    MALLOC_ARENA_MAX: "2"
    MALLOC_MMAP_THRESHOLD_: "131072"
  depends_on:
    postgres:
      condition: service_healthy
  restart: unless-stopped

services:
  cctnet:
    build: .
    image: cctnet-service:latest
    profiles: ["single"]
    ports:
      - "8000:8000"
    environment:
      CCTNET_HOST: 0.0.0.0
      CCTNET_DATA_DIR: /data
      MALLOC_ARENA_MAX: "2"
      MALLOC_MMAP_THRESHOLD_: "131072"
    volumes:
      - cctnet-data:/data
    restart: unless-stopped

  postgres:
    image: postgres:16
    profiles: ["replicas"]
    environment:
      POSTGRES_USER: cctnet
      POSTGRES_PASSWORD: ${CCTNET_DB_PASSWORD:-cctnet}
      POSTGRES_DB: cctnet
    volumes:
      - cctnet-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U cctnet -d cctnet"]
      interval: 5s
      timeout: 5s
      retries: 12
    restart: unless-stopped

  cctnet-a: *replica
  cctnet-b: *replica

  nginx:
    image: nginx:1.27
    profiles: ["replicas"]
    ports:
      - "8000:80"
    volumes:
      - ./deploy/nginx.conf:/etc/nginx/conf.d/default.conf:ro
    depends_on:
      - cctnet-a
      - cctnet-b
    restart: unless-stopped

volumes:
  cctnet-data: {}
  cctnet-pg: {}
