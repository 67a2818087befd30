# docker compose up --build: the service on :8000 with its SQLite store in a named volume.
# Auth is on: create a key with `docker compose exec cctnet cctnet create-key --role admin --data-dir /data`.
services:
  cctnet:
    build: .
    image: cctnet-service:latest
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

volumes:
  cctnet-data: {}
