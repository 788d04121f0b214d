# The server's results: /runs/<RUN_NAME>/config.toml, metrics.jsonl, summary.json and
# checkpoint.npz (a restarted server resumes from it). One writer, the server: ReadWriteOnce.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: cvfl-runs
  labels:
    app.kubernetes.io/name: cvfl
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 1Gi
