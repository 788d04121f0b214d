# A finite run: the MEC server as a Job, complete when the server has run the configured
# rounds and exited 0; a failed server is retried and resumes from its checkpoint
# (docs/kubernetes.md).  kubectl apply -k deploy/k8s/job
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: cvfl
resources:
  - ../common
  - server-job.yaml
