# The vehicles: pod cvfl-vehicle-<i> is vehicle i. Its init container takes vehicle-<i>.crt/.key
# from the Secret cvfl-vehicle-tls into the pod's own /pki (scripts.yaml); the vehicle then
# runs `--vehicle-id i` with that certificate, and advertises its V2V service at its pod IP.
#
# replicas must equal run.vehicles of config.yaml, and the Secret must hold vehicle-0 ..
# vehicle-<replicas-1> (docs/kubernetes.md). A vehicle ends when the server shuts the run
# down; Kubernetes starts it again and it waits for the next run (scale to 0 when done).
apiVersion: v1
kind: Service
metadata:
  name: cvfl-vehicle
  labels:
    app.kubernetes.io/name: cvfl
    app.kubernetes.io/component: vehicle
spec:
  clusterIP: None  # the StatefulSet's governing Service: a DNS name per pod, no load balancing
  selector:
    app.kubernetes.io/name: cvfl
    app.kubernetes.io/component: vehicle
  ports:
    - name: v2v
      port: 50052
      targetPort: v2v
      protocol: TCP
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: cvfl-vehicle
  labels:
    app.kubernetes.io/name: cvfl
    app.kubernetes.io/component: vehicle
spec:
  serviceName: cvfl-vehicle
  replicas: 10
  podManagementPolicy: Parallel  # all vehicles at once: the server waits for every one to join
  selector:
    matchLabels:
      app.kubernetes.io/name: cvfl
      app.kubernetes.io/component: vehicle
  template:
    metadata:
      labels:
        app.kubernetes.io/name: cvfl
        app.kubernetes.io/component: vehicle
    spec:
      automountServiceAccountToken: false  # a vehicle never calls the Kubernetes API
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001  # the image's user cvfl (docker/Dockerfile)
        runAsGroup: 10001
        fsGroup: 10001  # the Secret's files and the pod's /pki are group cvfl's
      initContainers:
        - name: pki
          image: cvfl:latest
          imagePullPolicy: IfNotPresent
          command: [sh, /opt/cvfl/vehicle-pki.sh]
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
          securityContext:
            allowPrivilegeEscalation: false
          volumeMounts:
            - name: scripts
              mountPath: /opt/cvfl
              readOnly: true
            - name: all-vehicles-tls
              mountPath: /secret
              readOnly: true
            - name: pki
              mountPath: /pki
      containers:
        - name: vehicle
          image: cvfl:latest
          imagePullPolicy: IfNotPresent
          command: [sh, /opt/cvfl/vehicle.sh]
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: POD_IP
              valueFrom:
                fieldRef:
                  fieldPath: status.podIP
          ports:
            - name: v2v
              containerPort: 50052
              protocol: TCP
            - name: health  # plaintext grpc.health.v1 Check only, for the kubelet (docs/ops.md)
              containerPort: 50060
              protocol: TCP
          lifecycle:
            preStop:  # SIGINT stops it at once (exit 130), before Kubernetes sends SIGTERM (143)
              exec:
                command: [sh, -c, "kill -INT 1"]
          readinessProbe:  # SERVING once the vehicle has joined the run (grpc.health.v1, docs/ops.md)
            grpc:
              port: 50060
            periodSeconds: 5
          resources:
            requests:
              cpu: 100m
              memory: 256Mi
          securityContext:
            allowPrivilegeEscalation: false
          volumeMounts:
            - name: scripts
              mountPath: /opt/cvfl
              readOnly: true
            - name: pki
              mountPath: /pki
              readOnly: true
            - name: ca
              mountPath: /tls
              readOnly: true
            - name: dataset
              mountPath: /data
              readOnly: true
      volumes:
        - name: scripts
          configMap:
            name: cvfl-scripts
        - name: all-vehicles-tls  # the init container's only
          secret:
            secretName: cvfl-vehicle-tls
            defaultMode: 0440
        - name: pki  # this vehicle's certificate and key, in memory
          emptyDir:
            medium: Memory
            sizeLimit: 1Mi
        - name: ca  # the CA and its revocation list, updated in place when the Secret is (then SIGHUP)
          secret:
            secretName: cvfl-vehicle-tls
            defaultMode: 0440
            items:
              - key: ca.crt
                path: ca.crt
              - key: crl.pem
                path: crl.pem
        - name: dataset  # the IDX files, read-only (kind: deploy/k8s/kind.yaml mounts them into the node)
          hostPath:
            path: /usr/share/datasets/fashion-mnist
            type: Directory
