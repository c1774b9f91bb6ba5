# The six Cybo-Waiter services, one container each, on the simulated body.
# Run it through deploy/compose/compose (it points CONTAINERS_CONF at
# deploy/containers.conf and writes the agent's token file on first use):
#
#   deploy/image/build                    # localhost/cybo:dev from target/release/cybo
#   deploy/compose/compose up -d
#   deploy/compose/compose ps
#   deploy/compose/compose down -v
#
# The services talk over the project network by service name; each listens
# on 0.0.0.0 inside its own container. Only the agent is published, and only
# on the host's loopback: the HTTP/JSON API on 127.0.0.1:${CW_HTTP_PORT}
# (default 8051) and gRPC on 127.0.0.1:${CW_GRPC_PORT} (default 50051).
# An API reachable beyond loopback needs bearer tokens, so the agent reads
# them from secrets/agent.toml (mode 0600 on the host, made by the wrapper).
#
# Variables read here and by the scripts are CW_* (CW_IMAGE, CW_HTTP_PORT,
# CW_GRPC_PORT, CW_EXECUTION, CW_BRIDGE, CW_BRIDGE_BACKEND), never CYBO_*: the services refuse unknown CYBO_* variables.
#
# Health checks are real gRPC health checks (grpc.health.v1) made by the
# image's bash probe, `grpc-health 127.0.0.1:PORT SERVICE`. Podman runs
# them on a timer only where systemd is PID 1; elsewhere
# `podman healthcheck run <container>` runs them on demand (.ci/containers
# does that).

name: cybo

x-service: &service
  image: ${CW_IMAGE:-localhost/cybo:dev}
  restart: unless-stopped
  networks: [cybo]
  stop_signal: SIGTERM
  # Longer than the agent's worst case: its running tasks stop within
  # server.drain_timeout_ms (5 s), then its servers drain within the same.
  stop_grace_period: 15s

x-env: &env
  CYBO_LOG: ${CYBO_LOG:-info}
  CYBO_LOG_FORMAT: ${CYBO_LOG_FORMAT:-plain}
  CYBO_SERVER__DRAIN_TIMEOUT_MS: "5000"
  # Prometheus GET /metrics: by default on each container's own loopback
  # (127.0.0.1:9464; .ci/containers reads it with podman exec). For a
  # Prometheus container on this network, listen on every interface:
  # CYBO_TELEMETRY__METRICS_LISTEN: 0.0.0.0:9464
  # OpenTelemetry trace export over OTLP/gRPC, opt-in: uncomment and point at
  # a collector reachable from the containers (service names default to
  # cybo-<service>).
  # OTEL_EXPORTER_OTLP_ENDPOINT: http://otel-collector:4317

x-health: &health
  interval: 10s
  timeout: 5s
  retries: 3
  start_period: 5s

services:
  planner:
    <<: *service
    command: ["planner", "--listen", "0.0.0.0:50052"]
    environment:
      <<: *env
    healthcheck:
      <<: *health
      test: ["CMD", "grpc-health", "127.0.0.1:50052", "cybo.v1.PlannerService"]

  grounding:
    <<: *service
    command: ["grounding", "--listen", "0.0.0.0:50053"]
    environment:
      <<: *env
    healthcheck:
      <<: *health
      test: ["CMD", "grpc-health", "127.0.0.1:50053", "cybo.v1.GroundingService"]

  supervisor:
    <<: *service
    command: ["supervisor", "--listen", "0.0.0.0:50054"]
    environment:
      <<: *env
    healthcheck:
      <<: *health
      test: ["CMD", "grpc-health", "127.0.0.1:50054", "cybo.v1.SupervisorService"]

  execution:
    <<: *service
    command: ["execution", "--listen", "0.0.0.0:50055"]
    environment:
      <<: *env
    healthcheck:
      <<: *health
      test: ["CMD", "grpc-health", "127.0.0.1:50055", "cybo.v1.ExecutionService"]

  bridge:
    <<: *service
    command: ["bridge", "--listen", "0.0.0.0:50056"]
    environment:
      <<: *env
      # The embedded simulated body, stepped in lockstep by the agent.
      CYBO_BRIDGE__BACKEND: sim
      CYBO_BRIDGE__REALTIME: "false"
    healthcheck:
      <<: *health
      test: ["CMD", "grpc-health", "127.0.0.1:50056", "cybo.v1.BridgeService"]

  agent:
    <<: *service
    command: ["agent", "--listen", "0.0.0.0:50051"]
    # Start order only (the agent connects to the others when a task starts).
    # execution and bridge are left out so that the workstation half of a
    # real robot can run without them (docs/deploy.md):
    #   CW_EXECUTION=<robot-ip>:50055 CW_BRIDGE=<robot-ip>:50056 CW_BRIDGE_BACKEND=g1 \
    #     deploy/compose/compose up -d planner grounding supervisor agent
    # (the agent picks a built-in sim scene for a task without one only
    # when it knows its bridge is the simulated one)
    depends_on: [planner, grounding, supervisor]
    environment:
      <<: *env
      CYBO_CONFIG: /etc/cybo/agent.toml
      CYBO_AGENT__HTTP_LISTEN: 0.0.0.0:8051
      CYBO_AGENT__PLANNER: planner:50052
      CYBO_AGENT__GROUNDING: grounding:50053
      CYBO_AGENT__SUPERVISOR: supervisor:50054
      CYBO_AGENT__EXECUTION: ${CW_EXECUTION:-execution:50055}
      CYBO_AGENT__BRIDGE: ${CW_BRIDGE:-bridge:50056}
      CYBO_BRIDGE__BACKEND: ${CW_BRIDGE_BACKEND:-sim}
    volumes:
      - ./secrets/agent.toml:/etc/cybo/agent.toml:ro
      - agent-data:/var/lib/cybo
    ports:
      - "127.0.0.1:${CW_HTTP_PORT:-8051}:8051"
      - "127.0.0.1:${CW_GRPC_PORT:-50051}:50051"
    healthcheck:
      <<: *health
      test: ["CMD", "grpc-health", "127.0.0.1:50051", "cybo.v1.AgentService"]

networks:
  cybo: {}

volumes:
  agent-data: {}
