# Only ubrl's own pods reach the training pod, and only on its two gRPC ports; eval needs no
# network at all.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: ubrl-train-ingress
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/component: train
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: ubrl
      ports:
        - {port: 50051, protocol: TCP}
        - {port: 50052, protocol: TCP}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: ubrl-eval-isolated
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/component: eval
  policyTypes: [Ingress, Egress]
