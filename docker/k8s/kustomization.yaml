# kubectl apply -k docker/k8s   (after the PVCs csp-bundle and csp-triton-models and the
# secret csp-token exist; see README.md)
#
# The gateway's image must be built and pushed first; nothing pulls `csp-server` as written:
#   docker build -f docker/Dockerfile -t REGISTRY/csp/server:TAG . && docker push REGISTRY/csp/server:TAG
#   (cd docker/k8s && kustomize edit set image csp-server=REGISTRY/csp/server:TAG)
# Until then it names registry.invalid (a name that never resolves), so pods fail with
# ErrImagePull naming it instead of running some other image.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - triton.yaml
  - gateway.yaml
  - policies.yaml
images:
  - name: csp-server
    newName: registry.invalid/csp/server
    newTag: build-and-push-docker-Dockerfile
