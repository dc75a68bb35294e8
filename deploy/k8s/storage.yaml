# Stages, curves, the replay snapshot and the report: written by the training pod, read by eval.
# ReadWriteMany lets eval run on any node; on a single-node cluster ReadWriteOnce is enough.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: ubrl-runs
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 10Gi
