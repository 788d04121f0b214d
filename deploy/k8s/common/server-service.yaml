# The MEC server's address for the vehicles: cvfl-server:50051, a name the server's
# certificate must hold (cvfl certs DIR --server-name cvfl-server, docs/kubernetes.md).
apiVersion: v1
kind: Service
metadata:
  name: cvfl-server
  labels:
    app.kubernetes.io/name: cvfl
    app.kubernetes.io/component: server
spec:
  selector:
    app.kubernetes.io/name: cvfl
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
