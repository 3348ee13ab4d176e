# Disruption budgets and network policies for gateway.yaml and triton.yaml.
#
# PodDisruptionBudgets: a node drain (upgrade, autoscaler) takes at most one gateway replica
# and at most one Triton host at a time, so robots keep a gateway and the gateway keeps a
# Triton to fail over to.
#
# NetworkPolicies (they need a CNI that enforces them): Triton answers only the gateways (gRPC)
# and Prometheus in this namespace (metrics), and sends nothing; the gateways take robots'
# traffic (gRPC, openpi, Zenoh) from anywhere, HTTP (probes, /metrics) from this namespace, and
# talk only to Triton and DNS. Kubelet probes come from the node and are not affected.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: csp-gateway
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: csp-gateway}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: csp-triton
spec:
  maxUnavailable: 1 # over both Triton Deployments: one host drained at a time
  selector:
    matchLabels: {app.kubernetes.io/name: csp-triton}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: csp-triton
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: csp-triton}
  policyTypes: [Ingress, Egress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {app.kubernetes.io/name: csp-gateway}
      ports:
        - {protocol: TCP, port: 8001}
    - from:
        - podSelector: {} # Prometheus in this namespace
      ports:
        - {protocol: TCP, port: 8002}
  egress: [] # Triton calls nothing
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: csp-gateway
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: csp-gateway}
  policyTypes: [Ingress, Egress]
  ingress:
    - ports: # robots, from wherever the Service is reachable (they need the token)
        - {protocol: TCP, port: 50051}
        - {protocol: TCP, port: 8001}
        - {protocol: TCP, port: 7447}
    - from:
        - podSelector: {} # probes' peers and Prometheus in this namespace
      ports:
        - {protocol: TCP, port: 8000}
  egress:
    - to:
        - podSelector:
            matchLabels: {app.kubernetes.io/name: csp-triton}
      ports:
        - {protocol: TCP, port: 8001}
    - to:
        - namespaceSelector: {}
          podSelector:
            matchLabels: {k8s-app: kube-dns}
      ports:
        - {protocol: UDP, port: 53}
        - {protocol: TCP, port: 53}
