# Actors on other nodes: an Indexed Job whose actor id is the completion index (offset past the
# training pod's local actors); transitions over gRPC to ubrl-replay, weights from ubrl-learner,
# both over TLS. They wait (and retry) until the training pod answers, and exit 0 at the budget.
apiVersion: batch/v1
kind: Job
metadata:
  name: ubrl-remote-actors
spec:
  completionMode: Indexed
  completions: 2
  parallelism: 2
  backoffLimit: 12
  template:
    metadata:
      labels:
        app.kubernetes.io/name: ubrl
        app.kubernetes.io/component: remote-actor
    spec:
      restartPolicy: OnFailure
      containers:
        - name: actor
          image: ubrl
          command: ["/bin/actor"]
          args: ["--id-from-env", "JOB_COMPLETION_INDEX", "--id-offset", "2",
                 "--learner", "ubrl-learner:50052", "--replay-grpc", "ubrl-replay:50051",
                 "--connect-timeout", "600", "--replay-timeout", "120"]
          env:
            - {name: UBRL_TOKEN_FILE, value: /run/secrets/ubrl/token}
            - {name: UBRL_TLS_CA, value: /run/secrets/ubrl/ca.pem}
          volumeMounts:
            - {name: secrets, mountPath: /run/secrets/ubrl, readOnly: true}
      volumes:
        - name: secrets
          secret:
            secretName: ubrl-secrets
            items:
              - {key: token, path: token}
              - {key: ca.pem, path: ca.pem}
            defaultMode: 0400
