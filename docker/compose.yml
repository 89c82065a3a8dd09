# Plant, recorder and 5 agents of one formation run, each a container of the
# formation image (docker/Dockerfile), all in the host's network namespace: the plant
# listens on a loopback endpoint, every other process connects to it.
# Made by `formation compose scenarios/formation.toml -o docker/compose.yml`; do not edit, make it again.
#
#   docker-compose -f docker/compose.yml up      # returns when every process has exited
#   docker-compose -f docker/compose.yml down    # removes the stopped containers
#
# Variables, from the environment or a .env file beside this one (default after ':-'):
#   FORMATION_IMAGE       the image
#   FORMATION_SCENARIOS   directory holding the scenario file, mounted read-only at /scenarios
#   FORMATION_SCENARIO    the scenario file in it
#   FORMATION_RUN_DIR     run directory, bind-mounted; the recorder writes run.mcap there
#                         (and refuses to overwrite one); relative paths start at this file
#   FORMATION_RUN_ID      run id: the key space formation/<run>/
#   FORMATION_ENDPOINT    the plant's Zenoh endpoint, on loopback
#   FORMATION_MODE        lockstep (deterministic, equals formation sim) or realtime
#   FORMATION_CAN         auto (the host's vcan0 if it has one, else the Zenoh transport),
#                         socketcan:IFACE, zenoh:CHANNEL
#   FORMATION_USER        uid:gid the processes run as, e.g. "$(id -u):$(id -g)"
#   FORMATION_PERCEPTION_TIMEOUT  s an agent waits for perception before its safe stop
#   FORMATION_PLANT_ARGS  more plant arguments, e.g. "--set duration=5"
#   FORMATION_SCENARIO_DIGEST  sha256 of the scenario (formation compose prints it): the recorder
#                         and agents take only it; empty, they take the plant's (the router's) reply
version: "2.4"

x-formation: &formation
  image: ${FORMATION_IMAGE:-formation:latest}
  network_mode: host
  init: true
  restart: "no"
  user: "${FORMATION_USER:-0:0}"
  volumes:
    - ${FORMATION_SCENARIOS:-../scenarios}:/scenarios:ro
    - ${FORMATION_RUN_DIR:-../runs/compose}:/run-dir
  labels:
    formation.run: ${FORMATION_RUN_ID:-compose}

services:
  plant:
    <<: *formation
    command: >-
      plant /scenarios/${FORMATION_SCENARIO:-formation.toml} --run ${FORMATION_RUN_ID:-compose} --can ${FORMATION_CAN:-auto}
      --listen ${FORMATION_ENDPOINT:-tcp/127.0.0.1:7447} --mode ${FORMATION_MODE:-lockstep} --wait-for-recorder
      ${FORMATION_PLANT_ARGS:-}
  recorder:
    <<: *formation
    stop_grace_period: 15s
    command: record --run ${FORMATION_RUN_ID:-compose} --can ${FORMATION_CAN:-auto} --scenario-digest=${FORMATION_SCENARIO_DIGEST:-} --connect ${FORMATION_ENDPOINT:-tcp/127.0.0.1:7447} -o /run-dir/run.mcap
  agent-1:
    <<: *formation
    command: >-
      agent --id 1 --run ${FORMATION_RUN_ID:-compose} --can ${FORMATION_CAN:-auto} --scenario-digest=${FORMATION_SCENARIO_DIGEST:-} --connect ${FORMATION_ENDPOINT:-tcp/127.0.0.1:7447}
      --perception-timeout ${FORMATION_PERCEPTION_TIMEOUT:-2.0}
  agent-2:
    <<: *formation
    command: >-
      agent --id 2 --run ${FORMATION_RUN_ID:-compose} --can ${FORMATION_CAN:-auto} --scenario-digest=${FORMATION_SCENARIO_DIGEST:-} --connect ${FORMATION_ENDPOINT:-tcp/127.0.0.1:7447}
      --perception-timeout ${FORMATION_PERCEPTION_TIMEOUT:-2.0}
  agent-3:
    <<: *formation
    command: >-
      agent --id 3 --run ${FORMATION_RUN_ID:-compose} --can ${FORMATION_CAN:-auto} --scenario-digest=${FORMATION_SCENARIO_DIGEST:-} --connect ${FORMATION_ENDPOINT:-tcp/127.0.0.1:7447}
      --perception-timeout ${FORMATION_PERCEPTION_TIMEOUT:-2.0}
  agent-4:
    <<: *formation
    command: >-
      agent --id 4 --run ${FORMATION_RUN_ID:-compose} --can ${FORMATION_CAN:-auto} --scenario-digest=${FORMATION_SCENARIO_DIGEST:-} --connect ${FORMATION_ENDPOINT:-tcp/127.0.0.1:7447}
      --perception-timeout ${FORMATION_PERCEPTION_TIMEOUT:-2.0}
  agent-5:
    <<: *formation
    command: >-
      agent --id 5 --run ${FORMATION_RUN_ID:-compose} --can ${FORMATION_CAN:-auto} --scenario-digest=${FORMATION_SCENARIO_DIGEST:-} --connect ${FORMATION_ENDPOINT:-tcp/127.0.0.1:7447}
      --perception-timeout ${FORMATION_PERCEPTION_TIMEOUT:-2.0}
