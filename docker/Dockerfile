# One image for every process of a distributed run: plant, recorder and agents; and, with
# Dask installed ([dask]), the scheduler and workers of formation sweep --scheduler (docker/dask.yml).
#
#   docker build -f docker/Dockerfile -t formation .       # from the repository root
#   docker run --rm formation --help
#
# The build context is either the repository (the project is installed from source, its
# dependencies from the package index) or a wheelhouse holding a formation wheel and all
# its dependencies (`pip wheel -w DIR .`), installed offline with no network at all; the
# CI build (tools/launch/containers.py) uses the latter with --network none.
ARG BASE=python:3.11-slim
FROM ${BASE}

ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1
# The compiled control law (agent.compiled), made here once for every container of the image: ahead of
# time where the image has a C compiler, else numba's JIT cache.
ENV FORMATION_CACHE_DIR=/opt/formation/cache NUMBA_CACHE_DIR=/opt/formation/cache/numba
COPY . /src
RUN python3 -m venv /opt/formation \
 && if ls /src/formation-*.whl >/dev/null 2>&1; then \
        /opt/formation/bin/pip install -q --no-index --find-links /src 'formation[dask]'; \
    else \
        /opt/formation/bin/pip install -q '/src[dask]'; \
    fi \
 && rm -rf /src \
 && /opt/formation/bin/formation --version \
 && /opt/formation/bin/python -c "from formation.agent.compiled import prepare; prepare()"

# HOME=/tmp so that any --user works (matplotlib and Zenoh want a writable home).
ENV PATH=/opt/formation/bin:$PATH PYTHONUNBUFFERED=1 HOME=/tmp MPLBACKEND=Agg
LABEL org.opencontainers.image.title="formation" \
      org.opencontainers.image.description="plant, recorder and agent processes of a formation run"
ENTRYPOINT ["formation"]
CMD ["--help"]
