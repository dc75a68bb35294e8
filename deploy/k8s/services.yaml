# Stable names for the training pod's two gRPC endpoints (TLS; the certificate names both).
apiVersion: v1
kind: Service
metadata:
  name: ubrl-replay
spec:
  selector:
    app.kubernetes.io/component: train
  ports:
    - name: replay-grpc
      port: 50051
      targetPort: replay-grpc
      protocol: TCP
---
apiVersion: v1
kind: Service
metadata:
  name: ubrl-learner
spec:
  selector:
    app.kubernetes.io/component: train
  ports:
    - name: learner-grpc
      port: 50052
      targetPort: learner-grpc
      protocol: TCP
