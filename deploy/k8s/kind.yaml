# A kind cluster for the manifests (docs/kubernetes.md): one node that sees this machine's
# Fashion-MNIST (Debian's dataset-fashion-mnist) at the path the pods' hostPath volume names.
#   kind create cluster --name cvfl --config deploy/k8s/kind.yaml
kind: Cluster
apiVersion: kind.x-k8s.io/v1alpha4
nodes:
  - role: control-plane
    extraMounts:
      - hostPath: /usr/share/datasets/fashion-mnist
        containerPath: /usr/share/datasets/fashion-mnist
        readOnly: true
