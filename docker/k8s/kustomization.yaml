# kubectl apply -k docker/k8s   (after the PVCs csp-bundle and csp-triton-models and the
# secret csp-token exist; see README.md)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - triton.yaml
  - gateway.yaml
