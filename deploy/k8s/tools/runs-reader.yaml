# A pod that mounts the results volume read-only, to copy a finished Job's results out
# (a completed pod cannot be exec'd into):
#   kubectl -n cvfl apply -f deploy/k8s/tools/runs-reader.yaml
#   kubectl -n cvfl wait --for=condition=Ready pod/cvfl-runs-reader
#   kubectl -n cvfl cp cvfl-runs-reader:/runs/demo ./runs/k8s-demo
#   kubectl -n cvfl delete pod cvfl-runs-reader
apiVersion: v1
kind: Pod
metadata:
  name: cvfl-runs-reader
  labels:
    app.kubernetes.io/name: cvfl
    app.kubernetes.io/component: runs-reader
spec:
  automountServiceAccountToken: false
  restartPolicy: Never
  securityContext:
    runAsNonRoot: true
    runAsUser: 10001
    runAsGroup: 10001
    fsGroup: 10001
  containers:
    - name: reader
      image: cvfl:latest
      imagePullPolicy: IfNotPresent
      command: [sleep, "3600"]  # an hour to copy the results, then the pod ends
      securityContext:
        allowPrivilegeEscalation: false
      volumeMounts:
        - name: runs
          mountPath: /runs
          readOnly: true
  volumes:
    - name: runs
      persistentVolumeClaim:
        claimName: cvfl-runs
        readOnly: true
