# hitchfit: the REST service by default, or a batch fit:
#   docker build -t hitchfit .
#   docker run -p 8000:8000 -v hitchfit-data:/var/lib/hitchfit hitchfit
#   docker run --rm -v "$PWD/runs:/data:ro" -v "$PWD/out:/out" --user "$(id -u):$(id -g)" \
#       hitchfit fit /data --out /out
# and the pieces of a Dask cluster (docs/cluster.md; deploy/compose.yaml puts them together):
#   docker run --entrypoint dask hitchfit scheduler --port 8786 --no-dashboard
#   docker run -v hitchfit-data:/var/lib/hitchfit hitchfit worker tcp://scheduler:8786 --nworkers 4
#   docker run -e HITCHFIT_DASK_SCHEDULER=tcp://scheduler:8786 ... hitchfit
# Port 8786 (the scheduler) is for the cluster's private network only, never published.

# -- build: install hitchfit and its dependencies into a virtual environment ------------------
FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/hitchfit
WORKDIR /src
COPY pyproject.toml README.md ./
COPY model ./model
COPY optim ./optim
COPY app ./app
RUN /opt/hitchfit/bin/pip install --no-cache-dir ".[dask,s3]"

# -- run: the virtual environment on a clean slim image, as an unprivileged user --------------
FROM python:3.11-slim
# MPLBACKEND: no display in a container. LOG_CFG: pyswarms otherwise reconfigures the root logger
# and writes report.log into the working directory (failing where that is read-only).
# MPLCONFIGDIR: matplotlib's cache in a directory any --user can write. NUMBA_CACHE_DIR: the
# closed loop's compiled kernel cached there too (the package directory is read-only), so a
# container compiles it once, not in every process.
ENV PATH=/opt/hitchfit/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLBACKEND=Agg \
    MPLCONFIGDIR=/tmp/matplotlib \
    NUMBA_CACHE_DIR=/tmp/numba-cache \
    LOG_CFG=/opt/hitchfit/pyswarms-logging.yaml \
    HITCHFIT_DATA_DIR=/var/lib/hitchfit \
    HITCHFIT_PORT=8000
RUN useradd --system --uid 10001 --user-group --create-home --home-dir /var/lib/hitchfit hitchfit
COPY --from=build /opt/hitchfit /opt/hitchfit
COPY optim/pyswarms_logging.yaml /opt/hitchfit/pyswarms-logging.yaml
USER 10001:10001
# The closed loop's kernel compiled here, once, into NUMBA_CACHE_DIR (open to any --user), not in
# the first process of every container.
RUN python -c "from model.closed_loop import load_kernel; load_kernel()" \
    && chmod -R a+rwX /tmp/numba-cache
WORKDIR /var/lib/hitchfit
VOLUME ["/var/lib/hitchfit"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/health' % os.environ.get('HITCHFIT_PORT', '8000'), timeout=4)"]
ENTRYPOINT ["hitchfit"]
CMD ["serve", "--host", "0.0.0.0"]
