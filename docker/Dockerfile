# The RiskMap planning service: python -m service (uvicorn) on port 8000, serve extra only.
#
#   docker build -f docker/Dockerfile -t riskmap:0.1.0 .        (context = the repository root)
#   podman build --format docker -f docker/Dockerfile -t riskmap:0.1.0 .
#   docker run --rm -p 8000:8000 riskmap:0.1.0
#
# Plain Dockerfile syntax (no RUN --mount, no heredocs): podman 4.3 / buildah build it as is.
# Configuration: RISKMAP_* environment variables (service/settings.py, docs/deploy.md).

# ---- builder: the wheel of the project and a venv with the serve extra ----------------------
# The wheel holds the compiled planner kernels (riskmap/_kernels_c.c, setup.py): the builder has
# a C compiler, the runtime stage has none and needs none (the .so links only libc / libm).
FROM python:3.11-slim AS builder

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore

# gcc for the kernels; the Python headers come with the official image (a Debian-Python base
# needs python3-dev for them)
RUN apt-get update \
 && apt-get install -y --no-install-recommends gcc libc6-dev \
 && (python -c "import sysconfig, os, sys; sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()['include'], 'Python.h')))" \
     || apt-get install -y --no-install-recommends python3-dev) \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /src

# Dependencies first (their own layer, rebuilt only when pyproject.toml or the constraints
# change): the core dependencies plus the serve extra, read from pyproject.toml, never
# torch/onnx/SUMO/pyarrow, at the exact versions of requirements/constraints.txt (`./dev lock`).
COPY pyproject.toml README.md ./
COPY requirements/constraints.txt requirements/
RUN python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; print('\n'.join(p['dependencies'] + p['optional-dependencies']['serve']))" > /tmp/requirements.txt \
 && cat /tmp/requirements.txt \
 && python -m venv /opt/venv \
 && /opt/venv/bin/pip install -c requirements/constraints.txt -r /tmp/requirements.txt \
 && /opt/venv/bin/pip freeze

# The project itself, as a wheel (no dependencies: they are in the venv already).
COPY . .
RUN pip wheel --no-deps --wheel-dir /wheels . \
 && /opt/venv/bin/pip install --no-deps /wheels/riskmap-*.whl \
 && /opt/venv/bin/python -c "import sys; sys.path.remove(''); from riskmap import _kernels as k; s = k.status(); print('kernels:', s); sys.exit(0 if s['extension'] == 'loaded' else 'the wheel has no compiled kernels')" \
 && /opt/venv/bin/python -m pip uninstall -q -y pip setuptools
# Strip what a server never needs: the dependencies' test suites and numpy's C headers. The
# bytecode pip compiled is kept: with a read-only root filesystem nothing is cached at run time.
# Then check the venv (from /, so that the installed packages are imported, not /src).
RUN cd / \
 && find /opt/venv -depth -type d -name tests -path '*/site-packages/*' -exec rm -rf {} + \
 && find /opt/venv -depth -type d -name include -path '*/site-packages/numpy/*' -exec rm -rf {} + \
 && /opt/venv/bin/python -c "import service.app, onnxruntime, numpy; print('venv ok: onnxruntime', onnxruntime.__version__, 'numpy', numpy.__version__)" \
 && /opt/venv/bin/python -c "import importlib.util as u, sys; bad = [m for m in ('torch', 'onnx', 'pyarrow', 'sumolib', 'libsumo') if u.find_spec(m)]; sys.exit('unexpected in the image: %s' % bad if bad else 0)"

# ---- runtime: the venv, the default model, a non-root user ----------------------------------
FROM python:3.11-slim AS runtime

LABEL org.opencontainers.image.title="riskmap" \
      org.opencontainers.image.description="RiskMap real-time motion-planning service (plan-v1)" \
      org.opencontainers.image.licenses="Apache-2.0"

# A fixed uid/gid, so that Kubernetes' runAsNonRoot / runAsUser can check it.
RUN groupadd --system --gid 10001 riskmap \
 && useradd --system --uid 10001 --gid 10001 --no-create-home --home-dir /nonexistent \
            --shell /usr/sbin/nologin riskmap

COPY --from=builder /opt/venv /opt/venv
# The whole model folder: the service verifies the sha256 of every file manifest.json lists
# (predictor.pt included, although only predictor.onnx is loaded). Owned by root, read-only.
COPY models/default/ /opt/riskmap/models/default/

# host 0.0.0.0: inside a container the loopback default would be unreachable from outside.
# One worker and one thread per core (docs/deploy.md); override any RISKMAP_* at run time.
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    RISKMAP_HOST=0.0.0.0 \
    RISKMAP_PORT=8000 \
    RISKMAP_WORKERS=1 \
    RISKMAP_THREADS=1 \
    RISKMAP_MODEL_DIR=/opt/riskmap/models/default

WORKDIR /opt/riskmap
USER 10001:10001
EXPOSE 8000

# Liveness (python: no curl in the slim image). /readyz is the readiness endpoint (k8s probes).
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('RISKMAP_PORT', '8000'), timeout=4)"]

CMD ["python", "-m", "service"]
