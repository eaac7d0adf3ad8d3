# RiskMap with Docker Compose (or podman-compose), from the repository root:
#   docker compose -f docker/compose.yaml up --build -d service        # http://127.0.0.1:8000
#   docker compose -f docker/compose.yaml --profile load run --rm load  # 30 s load test
#   docker compose -f docker/compose.yaml --profile load run --rm --entrypoint cat load /out/load.json
#   docker compose -f docker/compose.yaml --profile load down -v
# Any RISKMAP_* below can be set in the shell or in docker/.env; docs/deploy.md lists them all.
name: riskmap

services:
  service:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: riskmap:0.1.0
    ports:
      - "${RISKMAP_PUBLISH:-8000}:8000"
    environment:
      RISKMAP_HOST: 0.0.0.0
      RISKMAP_PORT: "8000"
      # one uvicorn worker per core given to the container, one thread each (docs/deploy.md)
      RISKMAP_WORKERS: ${RISKMAP_WORKERS:-1}
      RISKMAP_THREADS: ${RISKMAP_THREADS:-1}
      RISKMAP_CONCURRENCY_LIMIT: ${RISKMAP_CONCURRENCY_LIMIT:-4}
      RISKMAP_BUDGET_MS: ${RISKMAP_BUDGET_MS:-100}
      RISKMAP_WARMUP_RUNS: ${RISKMAP_WARMUP_RUNS:-3}
      # When set, /v1/* need X-API-Key or Authorization: Bearer (unset: open). Uncomment to
      # pass it from the shell (an empty `${RISKMAP_API_KEY:-}` default is not interpolated
      # by podman-compose 1.0, which would then require the literal text as the key).
      # RISKMAP_API_KEY: ${RISKMAP_API_KEY}
    # Compose has no readiness probe: the healthcheck asks /readyz (200 after the warm-up), so
    # that `depends_on: condition: service_healthy` waits until plans are answered. The image's
    # own HEALTHCHECK (plain `docker run`) asks /healthz.
    healthcheck:
      test: python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 60s
    read_only: true
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    cpus: 2
    mem_limit: 1g
    restart: unless-stopped

  load:
    profiles: [load]
    build:
      context: ..
      dockerfile: docker/client.Dockerfile
    image: riskmap-client:0.1.0
    depends_on:
      service:
        condition: service_healthy
    command:
      - riskmap-client
      - load
      - --url
      - http://service:8000
      - --concurrency
      - "8"
      - --duration
      - "30"
      - --json
      - /out/load.json
    volumes:
      - load-out:/out

volumes:
  load-out:
