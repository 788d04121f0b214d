# The containers' commands, mounted at /opt/cvfl (tests/test_k8s.py runs them). Each ends
# in `exec`, so the program is the container's PID 1 and gets the signals itself: SIGHUP
# (re-read the revocation list) and the preStop hook's SIGINT (stop now). As PID 1, a
# process gets only the signals it handles: the programs handle SIGINT and SIGTERM.
apiVersion: v1
kind: ConfigMap
metadata:
  name: cvfl-scripts
  labels:
    app.kubernetes.io/name: cvfl
data:
  # The MEC server of run RUN_NAME, writing to /runs/RUN_NAME. A checkpoint there (a
  # restarted pod) resumes the run; without one no round was finished and the run starts
  # (over). A run that ran all its rounds (complete, or degraded: docs/outputs.md) is not run
  # again: WHEN_COMPLETE=exit ends the container (a Job), idle keeps it up (a Deployment,
  # whose container Kubernetes would restart).
  server.sh: |
    set -eu
    out="/runs/$RUN_NAME"
    ended="$(grep -soE '"status": "(complete|degraded)"' "$out/summary.json" | cut -d'"' -f4)"
    if [ -n "$ended" ]; then
      echo "cvfl-server: run $RUN_NAME is $ended ($out/summary.json); another RUN_NAME starts a new one"
      case "$WHEN_COMPLETE" in
        exit) exit 0 ;;
        idle) trap 'exit 0' INT TERM; sleep infinity & wait "$!"; exit 0 ;;
        *) echo "cvfl-server: WHEN_COMPLETE must be exit or idle, got '$WHEN_COMPLETE'" >&2; exit 10 ;;  # CONFIG
      esac
    fi
    if [ -f "$out/checkpoint.npz" ]; then mode=--resume; else mode=--force; fi
    exec cvfl-server --listen 0.0.0.0:50051 --config /etc/cvfl/config.toml --data-dir /data \
      --out "$out" "$mode" --tls-dir /pki --health-listen 0.0.0.0:50060 --log-level INFO "$@"

  # The init container of vehicle pod cvfl-vehicle-<i>: copies vehicle-<i>.crt/.key out of
  # the Secret of all vehicles (/secret) into the pod's own /pki, so the vehicle's container
  # holds its own key and no other. It exits as cvfl-vehicle would (docs/exit-codes.md).
  vehicle-pki.sh: |
    set -eu
    i="${POD_NAME##*-}"
    case "$i" in
      "" | *[!0-9]*) echo "cvfl-vehicle: the pod name '$POD_NAME' ends in no ordinal" >&2; exit 10 ;;  # CONFIG
    esac
    for file in "vehicle-$i.crt" "vehicle-$i.key"; do
      if [ ! -f "/secret/$file" ]; then
        echo "cvfl-vehicle: the Secret cvfl-vehicle-tls holds no $file: more replicas than vehicle certificates" \
          "(cvfl certs DIR --add N, then create the Secret again)" >&2
        exit 30  # IDENTITY: no certificate for this vehicle
      fi
    done
    install -m 0444 "/secret/vehicle-$i.crt" /pki/
    install -m 0400 "/secret/vehicle-$i.key" /pki/

  # Vehicle pod cvfl-vehicle-<i> is vehicle i, with certificate vehicle-<i>; other vehicles
  # reach its V2V service at the pod's IP.
  vehicle.sh: |
    set -eu
    i="${POD_NAME##*-}"
    case "$POD_IP" in
      *:*) host="[$POD_IP]" ;;
      *) host="$POD_IP" ;;
    esac
    exec cvfl-vehicle --server cvfl-server:50051 --vehicle-id "$i" \
      --v2v-listen 0.0.0.0:50052 --v2v-advertise "$host:50052" --data-dir /data \
      --tls-ca /tls/ca.crt --tls-crl /tls/crl.pem --tls-cert "/pki/vehicle-$i.crt" --tls-key "/pki/vehicle-$i.key" \
      --health-listen 0.0.0.0:50060 --log-level INFO "$@"
