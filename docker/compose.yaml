# cvfl on Docker: one MEC server and VEHICLES vehicle processes (docs/several-machines.md).
#
#   cp docker/.env.example docker/.env                      # optional: change the defaults
#   docker compose -f docker/compose.yaml up --build        # VEHICLES vehicles, ROUNDS rounds
#   docker compose -f docker/compose.yaml up --scale vehicle=20   (with VEHICLES=20)
#   docker compose -f docker/compose.yaml cp server:/runs/demo ./runs/
#
# Concept-shift demo: add `-f docker/compose.shift.yaml`. Vehicles on other machines:
# the `vehicle-host` service below (profile "hosts").
#
# One network: a vehicle listens for V2V on 0.0.0.0:50052 and the server, seeing the
# host 0.0.0.0, records the address the vehicle called it from (docs/decisions.md),
# which every other vehicle on this network can reach. A second network for V2V would
# need each replica to advertise its own address on it, which compose cannot template.
name: cvfl

x-cvfl-image: &cvfl-image
  image: ${CVFL_IMAGE:-cvfl:latest}
  build:
    context: ..
    dockerfile: docker/Dockerfile

x-dataset: &dataset
  # The IDX files, read-only; fails at start-up when the directory is missing.
  type: bind
  source: ${DATA_DIR:-/usr/share/datasets/fashion-mnist}
  target: /data
  read_only: true
  bind:
    create_host_path: false

services:
  server:
    <<: *cvfl-image
    command: >-
      cvfl-server --listen 0.0.0.0:50051 --config /etc/cvfl/config.toml --data-dir /data
      --vehicles ${VEHICLES:-10} --rounds ${ROUNDS:-10} --seed ${SEED:-1}
      --scenario ${SCENARIO:-freeway} --dataset ${DATASET:-fmnist} --model ${MODEL:-mlp}
      --algorithm ${ALGORITHM:-cvfl} --time-scale ${TIME_SCALE:-1}
      --out /runs/${RUN_NAME:-demo} --force --log-level ${LOG_LEVEL:-INFO} ${SERVER_ARGS:-}
    configs:
      - source: cvfl-config
        target: /etc/cvfl/config.toml
    volumes:
      - *dataset
      - runs:/runs
    ports:
      - "${SERVER_PORT:-50051}:50051"  # for vehicles on other machines
    networks: [cvfl]

  vehicle:
    <<: *cvfl-image
    # `--vehicle-id auto`: the server hands out the lowest free id, so replicas need
    # no per-replica setting; more replicas than VEHICLES are refused at join.
    command: >-
      cvfl-vehicle --server server:50051 --vehicle-id auto --v2v-listen 0.0.0.0:50052
      --data-dir /data --log-level ${LOG_LEVEL:-INFO}
    environment:
      CVFL_HEALTH_PORT: "50052"  # the image's HEALTHCHECK connects to the V2V service
    volumes:
      - *dataset
    depends_on:
      server:
        condition: service_healthy
    deploy:
      replicas: ${VEHICLES:-10}
    networks: [cvfl]

  # Vehicles on a machine other than the server's (or on every machine of a spread
  # fleet): on the host's network, so the address the server sees them call from is
  # the host's, reachable by vehicles elsewhere; V2V on any free port.
  #   CVFL_SERVER=mec.example.org:50051 docker compose -f docker/compose.yaml up vehicle-host --scale vehicle-host=5
  vehicle-host:
    <<: *cvfl-image
    profiles: [hosts]
    network_mode: host
    command: >-
      cvfl-vehicle --server ${CVFL_SERVER:-127.0.0.1:50051} --vehicle-id auto --v2v-listen 0.0.0.0:0
      --data-dir /data --log-level ${LOG_LEVEL:-INFO}
    environment:
      CVFL_HEALTH_PORT: ""  # V2V port unknown in advance: the HEALTHCHECK checks the process
    volumes:
      - *dataset

configs:
  cvfl-config:
    # The run's configuration, mounted read-only: any key of cvfl/common/config.py.
    # The server's flags and SERVER_ARGS (e.g. --set radio.resource_blocks=3) override it.
    content: |
      [network]
      # containers starting together on one host: more slack for the wall-clock waits
      grace_s = 60.0

volumes:
  runs:  # every run's config.toml, metrics.jsonl and summary.json, under /runs/RUN_NAME

networks:
  cvfl:
