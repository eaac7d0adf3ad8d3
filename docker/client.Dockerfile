# The RiskMap load-test client image: riskmap-client (the `client` extra: httpx, msgpack).
#
#   docker build -f docker/client.Dockerfile -t riskmap-client:0.1.0 .    (context = repo root)
#   docker run --rm --network host riskmap-client:0.1.0 riskmap-client load --url http://127.0.0.1:8000 ...
#
# Used by the `load` profile of docker/compose.yaml. Plain Dockerfile syntax (podman 4.3 builds it).

FROM python:3.11-slim AS builder

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore

WORKDIR /src
COPY . .
RUN python -m venv /opt/venv \
 && /opt/venv/bin/pip install -c requirements/constraints.txt ".[client]" \
 && /opt/venv/bin/python -m pip uninstall -q -y pip setuptools \
 && find /opt/venv -depth -type d -name tests -path '*/site-packages/*' -exec rm -rf {} +

FROM python:3.11-slim AS client

RUN groupadd --system --gid 10001 riskmap \
 && useradd --system --uid 10001 --gid 10001 --no-create-home --home-dir /nonexistent \
            --shell /usr/sbin/nologin riskmap \
 && mkdir /out && chown 10001:10001 /out

COPY --from=builder /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1

# /out: where `--json /out/load.json` writes; a named volume there starts owned by uid 10001.
WORKDIR /out
USER 10001:10001
CMD ["riskmap-client", "--help"]
