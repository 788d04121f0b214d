# The MEC server, kept running: a crash or a lost node restarts it, and it resumes the run
# from /runs/RUN_NAME/checkpoint.npz. One server at a time (Recreate): it locks its run
# directory, and the results volume is ReadWriteOnce.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: cvfl-server
  labels:
    app.kubernetes.io/name: cvfl
    app.kubernetes.io/component: server
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: cvfl
      app.kubernetes.io/component: server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: cvfl
        app.kubernetes.io/component: server
    spec:
      automountServiceAccountToken: false  # the server never calls the Kubernetes API
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001  # the image's user cvfl (docker/Dockerfile)
        runAsGroup: 10001
        fsGroup: 10001  # the Secret's files and the results volume are group cvfl's
      containers:
        - name: server
          image: cvfl:latest
          imagePullPolicy: IfNotPresent
          command: [sh, /opt/cvfl/server.sh]
          env:
            - name: RUN_NAME  # the run's directory on the results volume: /runs/RUN_NAME
              value: demo
            - name: WHEN_COMPLETE
              value: idle
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: health  # plaintext grpc.health.v1 Check only, for the kubelet (docs/ops.md)
              containerPort: 50060
              protocol: TCP
          lifecycle:
            preStop:  # SIGINT stops it at once (exit 130), before Kubernetes sends SIGTERM (143)
              exec:
                command: [sh, -c, "kill -INT 1"]
          readinessProbe:  # the Service sends vehicles here while they may join (grpc.health.v1, docs/ops.md)
            grpc:
              port: 50060
              service: cvfl.v1.Mec/Join
            periodSeconds: 5
          resources:
            requests:
              cpu: 500m
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
          volumeMounts:
            - name: scripts
              mountPath: /opt/cvfl
              readOnly: true
            - name: config
              mountPath: /etc/cvfl
              readOnly: true
            - name: pki
              mountPath: /pki
              readOnly: true
            - name: dataset
              mountPath: /data
              readOnly: true
            - name: runs
              mountPath: /runs
      volumes:
        - name: scripts
          configMap:
            name: cvfl-scripts
        - name: config
          configMap:
            name: cvfl-config
        - name: pki  # ca.crt, crl.pem, server.crt/.key; never ca.key (docs/kubernetes.md)
          secret:
            secretName: cvfl-server-tls
            defaultMode: 0440
        - name: dataset  # the IDX files, read-only (kind: deploy/k8s/kind.yaml mounts them into the node)
          hostPath:
            path: /usr/share/datasets/fashion-mnist
            type: Directory
        - name: runs
          persistentVolumeClaim:
            claimName: cvfl-runs
