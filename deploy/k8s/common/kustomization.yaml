# What both forms of a run share (docs/kubernetes.md): the run's configuration and the
# containers' scripts, the results volume, the server's Service and the vehicles'
# StatefulSet. Not applied alone: ../service (the server as a Deployment) or ../job (the
# server as a Job, a finite run) add the server.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - config.yaml
  - scripts.yaml
  - runs-pvc.yaml
  - server-service.yaml
  - vehicles.yaml
