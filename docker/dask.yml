# A Dask cluster for `formation sweep --scheduler`: one scheduler and two workers, each a
# container of the formation image (docker/Dockerfile, which installs formation[dask]),
# in the host's network namespace, every server listening on loopback.
#
#   docker-compose -f docker/dask.yml up -d        # scheduler on tcp://127.0.0.1:8786
#   formation sweep scenarios/formation.toml --seeds 0-999 --set robots=[] \
#       --set 'initial.box=[0,0,4,4]' --scheduler tcp://127.0.0.1:8786
#   docker-compose -f docker/dask.yml down
#
# More workers: docker-compose -f docker/dask.yml up -d --scale worker=4. The host's formation
# must be the image's version (the tasks are its functions). Variables (default after ':-'):
#   FORMATION_IMAGE    the image
#   DASK_PORT          the scheduler's port
#   DASK_DASHBOARD     the scheduler's dashboard, host:port (loopback)
version: "2.4"

services:
  scheduler:
    image: ${FORMATION_IMAGE:-formation:latest}
    network_mode: host
    init: true
    entrypoint: ["dask"]
    command: >-
      scheduler --host 127.0.0.1 --port ${DASK_PORT:-8786} --dashboard-address ${DASK_DASHBOARD:-127.0.0.1:8787}
  worker:
    image: ${FORMATION_IMAGE:-formation:latest}
    network_mode: host
    init: true
    scale: 2
    entrypoint: ["dask"]
    depends_on: [scheduler]
    command: >-
      worker tcp://127.0.0.1:${DASK_PORT:-8786} --host 127.0.0.1 --nthreads 1 --dashboard-address 127.0.0.1:0
