# ubrl on Kubernetes, plain core objects (no operator): the training pod as a Job (the replay
# service as a native sidecar, the learner, two local actors sharing shared memory), remote actors
# as an Indexed Job, eval as a Job on the same PersistentVolumeClaim, Services with stable names,
# and NetworkPolicies. See README "Running on a cluster"; overlays set the image, the run and its
# budget, the actor counts and the storage class.
#
#   deploy/tls/make-certs.sh certs
#   kubectl create secret generic ubrl-secrets --from-file=token=certs/token \
#     --from-file=ca.pem=certs/ca.pem --from-file=tls.crt=certs/server.pem --from-file=tls.key=certs/server.key
#   kubectl apply -k deploy/k8s
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/name: ubrl
      app.kubernetes.io/part-of: ubrl
    includeSelectors: false
resources:
  - storage.yaml
  - services.yaml
  - train.yaml
  - remote-actors.yaml
  - eval.yaml
  - network-policy.yaml
images:
  - name: ubrl
    newName: ubrl
    newTag: latest
