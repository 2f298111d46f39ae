# kubectl apply -k deploy/cluster/k8s
# First: build and push the image (../Dockerfile) and set it below, and create the rollout-signing
# key:  kubectl create namespace crowdnav
#       kubectl -n crowdnav create secret generic crowdnav-hmac --from-literal=hmac.key="$(openssl rand -hex 32)"
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: crowdnav
resources:
  - namespace.yaml
  - configmap.yaml
  - router.yaml
  - learner.yaml
  - actors.yaml
images:
  - name: crowdnav
    newName: registry.example.com/crowdnav
    newTag: latest
