# The MEC server as a Deployment: Kubernetes keeps it running, a restarted server resumes
# its run from the checkpoint, and once the run is complete it stays up idle so its
# results can be read (docs/kubernetes.md).  kubectl apply -k deploy/k8s/service
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: cvfl
resources:
  - ../common
  - server-deployment.yaml
