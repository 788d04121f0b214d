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
# Mutual TLS by default: the one-shot `certs` service writes a PKI (`cvfl certs`) into
# the volume `pki`; the server and every vehicle replica run with `--tls-dir /pki`, and
# a vehicle is the id its certificate names. TLS_ARGS=--insecure (docker/.env) runs
# them all in plaintext instead, where anyone who reaches the port can act as any
# vehicle: a trusted network only.
#
# All containers of this file share that one volume of keys, ca.key included, and the
# replicas pick certificates from it (each the lowest one no running replica holds): a
# trade-off of a demo on one host, where every container is the same operator's. On
# Kubernetes each pod gets its own Secret (ca.crt, crl.pem and one vehicle-<i>.crt/.key);
# across machines each host gets only its own vehicles' files (docs/several-machines.md).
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
  # The PKI, once per volume: a CA, the server's certificate (for the name `server`, and
  # CERTS_ARGS' --server-name: the names vehicles on other machines call it by),
  # vehicles 0..VEHICLES-1's and a CRL. Later `up`s keep it, issuing more vehicle
  # certificates from its CA when VEHICLES grew. A volume holding a ca.crt but no
  # ca.key (filled by hand, the CA kept elsewhere) is left as it is.
  certs:
    <<: *cvfl-image
    command:
      - sh
      - -c
      - >-
        if [ ! -f /pki/ca.crt ]; then
        cvfl certs /pki --vehicles ${VEHICLES:-10} --server-name server ${CERTS_ARGS:-};
        elif [ -f /pki/ca.key ]; then
        have=$$(ls /pki | grep -c '^vehicle-[0-9]*[.]crt$$');
        if [ "$$have" -lt ${VEHICLES:-10} ]; then cvfl certs /pki --add "$$((${VEHICLES:-10} - have))"; fi;
        fi
    volumes:
      - pki:/pki
    network_mode: none
    healthcheck:
      disable: true  # a one-shot: the server waits for it to exit 0

  server:
    <<: *cvfl-image
    command: >-
      cvfl-server --listen 0.0.0.0:50051 --config /etc/cvfl/config.toml --data-dir /data
      --vehicles ${VEHICLES:-10} --rounds ${ROUNDS:-10} --seed ${SEED:-1}
      --scenario ${SCENARIO:-freeway} --dataset ${DATASET:-fmnist} --model ${MODEL:-mlp}
      --algorithm ${ALGORITHM:-cvfl} --time-scale ${TIME_SCALE:-1}
      --out /runs/${RUN_NAME:-demo} --force --log-level ${LOG_LEVEL:-INFO} ${TLS_ARGS:---tls-dir /pki}
      --health-listen 127.0.0.1:50060 ${SERVER_ARGS:-}
    configs:
      - source: cvfl-config
        target: /etc/cvfl/config.toml
    volumes:
      - *dataset
      - runs:/runs
      - pki:/pki:ro
    depends_on:
      certs:
        condition: service_completed_successfully
    ports:
      - "${SERVER_PORT:-50051}:50051"  # for vehicles on other machines
    networks: [cvfl]

  vehicle:
    <<: *cvfl-image
    # `--vehicle-id auto` with --tls-dir: each replica claims the lowest vehicle
    # certificate in /pki that no running replica holds, and is the vehicle it names, so
    # replicas need no per-replica setting; a replica beyond VEHICLES finds none free and
    # exits. (With --insecure the server hands out the lowest free id at join.)
    command: >-
      cvfl-vehicle --server server:50051 --vehicle-id auto --v2v-listen 0.0.0.0:50052
      --data-dir /data --log-level ${LOG_LEVEL:-INFO} ${TLS_ARGS:---tls-dir /pki}
      --health-listen 127.0.0.1:50060 ${VEHICLE_ARGS:-}
    environment:
      CVFL_HEALTH_PORT: "50060"  # the image's HEALTHCHECK asks the vehicle's plaintext health port (loopback)
      CVFL_HEALTH_SERVICE: ""  # the vehicle as a whole: SERVING once it joined the run
    volumes:
      - *dataset
      - pki:/pki:ro
    depends_on:
      server:
        condition: service_healthy
    deploy:
      replicas: ${VEHICLES:-10}
    networks: [cvfl]

  # Vehicles on a machine other than the server's (or on every machine of a spread
  # fleet): on the host's network, so the address the server sees them call from is
  # the host's, reachable by vehicles elsewhere; V2V on any free port.
  #
  # TLS: this machine's certificates in the volume cvfl-vehicle-pki, made by hand from
  # the MEC machine's PKI: ca.crt, crl.pem and this host's vehicle-<i>.crt/.key only,
  # never ca.key (docs/several-machines.md). The server's certificate must name the host
  # in CVFL_SERVER: create the PKI with CERTS_ARGS=--server-name mec.example.org.
  #   (on the MEC machine)  docker run --rm -v cvfl_pki:/pki:ro cvfl:latest \
  #                           tar -C /pki -cf - ca.crt crl.pem vehicle-0.crt vehicle-0.key ... > host-a.tar
  #   (on this machine)     docker run --rm -i -v cvfl-vehicle-pki:/pki cvfl:latest tar -C /pki -xf - < host-a.tar
  #   CVFL_SERVER=mec.example.org:50051 docker compose -f docker/compose.yaml up vehicle-host --scale vehicle-host=5
  vehicle-host:
    <<: *cvfl-image
    profiles: [hosts]
    network_mode: host
    command: >-
      cvfl-vehicle --server ${CVFL_SERVER:-127.0.0.1:50051} --vehicle-id auto --v2v-listen 0.0.0.0:0
      --data-dir /data --log-level ${LOG_LEVEL:-INFO} ${TLS_ARGS:---tls-dir /pki} ${VEHICLE_ARGS:-}
    environment:
      CVFL_HEALTH_PORT: ""  # replicas share the host's network (one port each): the HEALTHCHECK checks the process
    volumes:
      - *dataset
      - vehicle-pki:/pki:ro

configs:
  cvfl-config:
    # The run's configuration, mounted read-only: any key of cvfl/core/config.py.
    # The server's flags and SERVER_ARGS (e.g. --set radio.resource_blocks=3) override it.
    content: |
      [network]
      # containers starting together on one host: more slack for the wall-clock waits
      grace_s = 60.0

volumes:
  runs:  # every run's config.toml, metrics.jsonl and summary.json, under /runs/RUN_NAME
  pki:  # the PKI of the `certs` service: ca.crt/.key, server.crt/.key, vehicle-<i>.crt/.key, crl.pem
  vehicle-pki:  # vehicle-host only: this machine's share of the PKI, filled by hand (above)
    name: cvfl-vehicle-pki
    external: true

networks:
  cvfl:
