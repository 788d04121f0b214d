# The concept-shift demo (paper §V-A): vehicle groups swap label pairs, and at round
# CLUSTERING_ROUND the server clusters the vehicles' raw updates (Step 5) into one
# model version per cluster. An override of compose.yaml (its `certs` service, PKI
# volume and mutual TLS unchanged; the server's command is replaced, so it repeats
# TLS_ARGS):
#
#   docker compose -f docker/compose.yaml -f docker/compose.shift.yaml up --build
#   docker compose -f docker/compose.yaml -f docker/compose.shift.yaml cp server:/runs/shift ./runs/
services:
  server:
    command: >-
      cvfl-server --listen 0.0.0.0:50051 --config /etc/cvfl/config.toml --data-dir /data
      --shift --vehicles ${VEHICLES:-10} --rounds ${ROUNDS:-10} --seed ${SEED:-1}
      --scenario ${SCENARIO:-freeway} --dataset ${DATASET:-fmnist} --model ${MODEL:-mlp}
      --algorithm ${ALGORITHM:-cvfl} --time-scale ${TIME_SCALE:-1}
      --out /runs/${RUN_NAME:-shift} --force --log-level ${LOG_LEVEL:-INFO} ${TLS_ARGS:---tls-dir /pki}
      --health-listen 127.0.0.1:50060 ${SERVER_ARGS:-}

configs:
  cvfl-config:
    content: |
      [network]
      grace_s = 60.0

      [clustering]
      # t_c (the paper: 25 of 50 rounds); every vehicle sends its raw update then
      round = ${CLUSTERING_ROUND:-5}
      fraction = 1.0
