# The training pod: replay-config (init), the replay service (native sidecar: restartPolicy
# Always, ready once `replay stats` answers), the learner and two local actors. Containers of a
# pod share the IPC namespace; /dev/shm and iceoryx2's folder are shared memory-backed emptyDirs.
# The Job succeeds when the learner and the actors exit 0 at the frame budget; a learner that is
# restarted resumes from its last stage, and one asked to serve a finished run exits 0.
apiVersion: batch/v1
kind: Job
metadata:
  name: ubrl-train
spec:
  backoffLimit: 6
  template:
    metadata:
      labels:
        app.kubernetes.io/name: ubrl
        app.kubernetes.io/component: train
    spec:
      restartPolicy: OnFailure
      terminationGracePeriodSeconds: 120
      initContainers:
        - name: replay-config
          image: ubrl
          command: ["/bin/learner"]
          args: ["replay-config", "--run", "k8s", "--runs-dir", "/work/runs", "--frames", "20000",
                 "--config", "/etc/ubrl/run.toml", "--scenario-config", "/etc/ubrl/scenario-cases.toml",
                 "--out", "/work/runs/k8s/replay.toml"]
          volumeMounts:
            - {name: runs, mountPath: /work/runs}
        - name: replay
          image: ubrl
          restartPolicy: Always
          command: ["/bin/replay"]
          args: ["serve", "--config", "/work/runs/k8s/replay.toml", "--grpc-addr", "0.0.0.0:50051",
                 "--ipc-service", "ubrl/replay/transitions/v1",
                 "--snapshot", "/work/runs/k8s/replay.snapshot", "--restore"]
          env: &server-env
            - {name: UBRL_TOKEN_FILE, value: /run/secrets/ubrl/token}
            - {name: UBRL_TLS_CA, value: /run/secrets/ubrl/ca.pem}
            - {name: UBRL_TLS_CERT, value: /run/secrets/ubrl/tls.crt}
            - {name: UBRL_TLS_KEY, value: /run/secrets/ubrl/tls.key}
          ports:
            - {name: replay-grpc, containerPort: 50051, protocol: TCP}
          startupProbe:
            exec:
              command: ["/bin/replay", "stats", "--addr", "localhost:50051"]
            periodSeconds: 2
            failureThreshold: 60
          volumeMounts: &shared-mounts
            - {name: runs, mountPath: /work/runs}
            - {name: dshm, mountPath: /dev/shm}
            - {name: iceoryx2, mountPath: /tmp/iceoryx2}
            - {name: secrets, mountPath: /run/secrets/ubrl, readOnly: true}
      containers:
        - name: learner
          image: ubrl
          command: ["/bin/learner"]
          args: ["serve", "--run", "k8s", "--runs-dir", "/work/runs", "--frames", "20000",
                 "--stage-every", "5000", "--config", "/etc/ubrl/run.toml",
                 "--scenario-config", "/etc/ubrl/scenario-cases.toml",
                 "--replay", "localhost:50051", "--listen", "0.0.0.0:50052"]
          env: *server-env
          ports:
            - {name: learner-grpc, containerPort: 50052, protocol: TCP}
          volumeMounts: *shared-mounts
        - name: actor-0
          image: ubrl
          command: ["/bin/actor"]
          args: ["--id", "0", "--learner", "localhost:50052", "--ipc-service", "ubrl/replay/transitions/v1",
                 "--tb-dir", "/work/runs/k8s/tb/actor-0"]
          env: &client-env
            - {name: UBRL_TOKEN_FILE, value: /run/secrets/ubrl/token}
            - {name: UBRL_TLS_CA, value: /run/secrets/ubrl/ca.pem}
          volumeMounts: *shared-mounts
        - name: actor-1
          image: ubrl
          command: ["/bin/actor"]
          args: ["--id", "1", "--learner", "localhost:50052", "--ipc-service", "ubrl/replay/transitions/v1",
                 "--tb-dir", "/work/runs/k8s/tb/actor-1"]
          env: *client-env
          volumeMounts: *shared-mounts
      volumes:
        - name: runs
          persistentVolumeClaim: {claimName: ubrl-runs}
        - name: dshm
          emptyDir: {medium: Memory, sizeLimit: 1Gi}
        - name: iceoryx2
          emptyDir: {medium: Memory, sizeLimit: 64Mi}
        - name: secrets
          secret:
            secretName: ubrl-secrets
            defaultMode: 0400
