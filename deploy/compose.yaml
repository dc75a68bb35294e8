# ubrl on Docker Compose: the replay service, the learner, two local actors (iceoryx2 shared
# memory with the replay service: its IPC namespace and the iceoryx2 folder) and one remote actor
# on another network (gRPC over TLS), then `eval protocol` once the learner has finished. The same
# run as `deploy/run-local.sh` (the case library, 20,000 decisions, a stage every 5,000).
#
#   deploy/container/build.sh                  # the image, ubrl:latest (FROM scratch)
#   deploy/tls/make-certs.sh deploy/secrets    # CA, server certificate, token
#   docker compose -f deploy/compose.yaml up   # or docker-compose; Ctrl-C once eval has exited
#
# deploy/compose.sh does all three and stops when the report is written. Settings (environment):
# UBRL_IMAGE, UBRL_RUN (compose), UBRL_FRAMES (20000), UBRL_STAGE_EVERY (5000), UBRL_RUN_CONFIG
# (a run config file, default deploy/run.toml), UBRL_EVAL_EPISODES (eval's default), UBRL_RUNS
# (where runs go: ../runs, this checkout's runs/), UBRL_SECRETS (./secrets).
# Every link between containers is TLS with the bearer token; the token and keys are secrets.

x-common: &common
  image: ${UBRL_IMAGE:-ubrl:latest}
  init: false
  environment: &env
    RUST_LOG: ${RUST_LOG:-info}
    UBRL_TOKEN_FILE: /run/secrets/ubrl_token
    UBRL_TLS_CA: /run/secrets/ubrl_ca
  secrets: [ubrl_token, ubrl_ca]

x-server-env: &server-env
  <<: *env
  UBRL_TLS_CERT: /run/secrets/ubrl_tls_cert
  UBRL_TLS_KEY: /run/secrets/ubrl_tls_key

services:
  # One-shot: the replay service's config (capacity, alpha, samples per insert) from the run config.
  replay-config:
    image: ${UBRL_IMAGE:-ubrl:latest}
    environment:
      RUST_LOG: ${RUST_LOG:-info}
    entrypoint: ["/bin/learner"]
    command: ["replay-config", "--run", "${UBRL_RUN:-compose}", "--runs-dir", "/work/runs",
              "--frames", "${UBRL_FRAMES:-20000}", "--config", "/etc/ubrl/run.toml",
              "--scenario-config", "/etc/ubrl/scenario-cases.toml",
              "--out", "/work/runs/${UBRL_RUN:-compose}/replay.toml"]
    volumes:
      - ${UBRL_RUNS:-../runs}:/work/runs
      - ${UBRL_RUN_CONFIG:-./run.toml}:/etc/ubrl/run.toml:ro
    network_mode: none

  replay:
    <<: *common
    entrypoint: ["/bin/replay"]
    command: ["serve", "--config", "/work/runs/${UBRL_RUN:-compose}/replay.toml",
              "--grpc-addr", "0.0.0.0:50051", "--ipc-service", "ubrl/replay/transitions/v1",
              "--snapshot", "/work/runs/${UBRL_RUN:-compose}/replay.snapshot", "--restore"]
    environment: *server-env
    secrets: [ubrl_token, ubrl_ca, ubrl_tls_cert, ubrl_tls_key]
    ipc: shareable
    volumes:
      - ${UBRL_RUNS:-../runs}:/work/runs
      - iceoryx2:/tmp/iceoryx2
    networks: [train, remote]
    depends_on:
      replay-config: {condition: service_completed_successfully}
    healthcheck:
      test: ["CMD", "/bin/replay", "stats", "--addr", "localhost:50051"]
      interval: 2s
      timeout: 5s
      retries: 30
    restart: on-failure
    stop_grace_period: 60s

  learner:
    <<: *common
    entrypoint: ["/bin/learner"]
    command: ["serve", "--run", "${UBRL_RUN:-compose}", "--runs-dir", "/work/runs",
              "--frames", "${UBRL_FRAMES:-20000}", "--stage-every", "${UBRL_STAGE_EVERY:-5000}",
              "--config", "/etc/ubrl/run.toml", "--scenario-config", "/etc/ubrl/scenario-cases.toml",
              "--replay", "replay:50051", "--listen", "0.0.0.0:50052"]
    environment: *server-env
    secrets: [ubrl_token, ubrl_ca, ubrl_tls_cert, ubrl_tls_key]
    volumes:
      - ${UBRL_RUNS:-../runs}:/work/runs
      - ${UBRL_RUN_CONFIG:-./run.toml}:/etc/ubrl/run.toml:ro
    networks: [train, remote]
    depends_on:
      replay: {condition: service_healthy}
    restart: on-failure
    stop_grace_period: 60s

  actor-0: &local-actor
    <<: *common
    entrypoint: ["/bin/actor"]
    command: ["--id", "0", "--learner", "learner:50052", "--ipc-service", "ubrl/replay/transitions/v1",
              "--tb-dir", "/work/runs/${UBRL_RUN:-compose}/tb/actor-0"]
    ipc: "service:replay"
    volumes:
      - ${UBRL_RUNS:-../runs}:/work/runs
      - iceoryx2:/tmp/iceoryx2
    networks: [train]
    depends_on: [learner]
    restart: on-failure

  actor-1:
    <<: *local-actor
    command: ["--id", "1", "--learner", "learner:50052", "--ipc-service", "ubrl/replay/transitions/v1",
              "--tb-dir", "/work/runs/${UBRL_RUN:-compose}/tb/actor-1"]

  # Another host's actor: no shared memory, only the `remote` network; transitions over gRPC.
  remote-actor-0:
    <<: *common
    entrypoint: ["/bin/actor"]
    command: ["--id", "2", "--learner", "learner:50052", "--replay-grpc", "replay:50051",
              "--replay-timeout", "120", "--tb-dir", "/work/runs/${UBRL_RUN:-compose}/tb/actor-2"]
    volumes:
      - ${UBRL_RUNS:-../runs}:/work/runs
    networks: [remote]
    depends_on: [learner]
    restart: on-failure

  # One-shot, after training: the paper's evaluation of every stage and REPORT.md.
  eval:
    image: ${UBRL_IMAGE:-ubrl:latest}
    entrypoint: ["/bin/eval"]
    command: ["protocol", "--run", "/work/runs/${UBRL_RUN:-compose}"]
    environment:
      RUST_LOG: ${RUST_LOG:-info}
      UBRL_EVAL_EPISODES: ${UBRL_EVAL_EPISODES:-all}
    volumes:
      - ${UBRL_RUNS:-../runs}:/work/runs
    network_mode: none
    depends_on:
      learner: {condition: service_completed_successfully}

networks:
  train: {}
  remote: {}

volumes:
  # iceoryx2's own folder, shared by the replay service and the local actors (with /dev/shm).
  iceoryx2:
    driver_opts: {type: tmpfs, device: tmpfs}

secrets:
  ubrl_token: {file: "${UBRL_SECRETS:-./secrets}/token"}
  ubrl_ca: {file: "${UBRL_SECRETS:-./secrets}/ca.pem"}
  ubrl_tls_cert: {file: "${UBRL_SECRETS:-./secrets}/server.pem"}
  ubrl_tls_key: {file: "${UBRL_SECRETS:-./secrets}/server.key"}
