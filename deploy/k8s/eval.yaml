# The paper's evaluation of the run, on the same claim: waits until the run's last stage holds
# its frame budget, then writes every table, plot and REPORT.md beside the stages.
apiVersion: batch/v1
kind: Job
metadata:
  name: ubrl-eval
spec:
  backoffLimit: 3
  template:
    metadata:
      labels:
        app.kubernetes.io/name: ubrl
        app.kubernetes.io/component: eval
    spec:
      restartPolicy: OnFailure
      containers:
        - name: eval
          image: ubrl
          command: ["/bin/eval"]
          args: ["protocol", "--run", "/work/runs/k8s", "--wait"]
          volumeMounts:
            - {name: runs, mountPath: /work/runs}
      volumes:
        - name: runs
          persistentVolumeClaim: {claimName: ubrl-runs}
