# egoavatar: the whole topology. `docker compose up --scale render=3` scales a stage (no fixed
# container names or host ports on workers). Stage services are reachable only on the internal
# network; the gateway is the only published service. `egoavatar stack up` runs these same
# services (same commands, same environment) as local processes.
name: egoavatar

x-stage: &stage
  image: egoavatar:${EGOAVATAR_VERSION:-latest}
  build:
    context: .
    dockerfile: services/Dockerfile
    args:
      TORCH_INDEX: ${TORCH_INDEX:-https://download.pytorch.org/whl/cpu}
  restart: unless-stopped
  read_only: true
  tmpfs: [/tmp]
  user: "10001:10001"
  depends_on:
    redis:
      condition: service_healthy
  networks: [internal]

x-stage-env: &stage-env
  EGOAVATAR_REDIS_URL: redis://:${REDIS_PASSWORD:-change-me}@redis:6379/0
  EGOAVATAR_GRPC_HOST: 0.0.0.0
  EGOAVATAR_METRICS_PORT: "9100"
  EGOAVATAR_LOG_LEVEL: ${EGOAVATAR_LOG_LEVEL:-INFO}
  EGOAVATAR_ORT_THREADS: "1"
  EGOAVATAR_TORCH_THREADS: "1"

services:
  redis:
    image: redis:7.0
    command: ["redis-server", "--requirepass", "${REDIS_PASSWORD:-change-me}", "--appendonly", "yes", "--appendfsync", "everysec"]
    volumes: [redis-data:/data]
    healthcheck:
      test: ["CMD-SHELL", "redis-cli -a \"$${REDIS_PASSWORD:-change-me}\" --no-auth-warning ping | grep PONG"]
      interval: 5s
      timeout: 2s
      retries: 10
    environment:
      REDIS_PASSWORD: ${REDIS_PASSWORD:-change-me}
    networks: [internal]

  pose:
    <<: *stage
    command: ["python", "services/pose/server.py"]
    environment:
      <<: *stage-env
      EGOAVATAR_STAGE: pose
      EGOAVATAR_GRPC_PORT: "50061"
    healthcheck:
      test: ["CMD", "python", "-m", "egoavatar.pipeline.healthcheck", "--port", "50061"]
      interval: 10s
      timeout: 5s
      retries: 6

  ik:
    <<: *stage
    command: ["python", "services/ik/server.py"]
    environment:
      <<: *stage-env
      EGOAVATAR_STAGE: ik
      EGOAVATAR_GRPC_PORT: "50062"
    healthcheck:
      test: ["CMD", "python", "-m", "egoavatar.pipeline.healthcheck", "--port", "50062"]
      interval: 10s
      timeout: 5s
      retries: 6

  geometry:
    <<: *stage
    command: ["python", "services/geometry/server.py"]
    environment:
      <<: *stage-env
      EGOAVATAR_STAGE: geometry
      EGOAVATAR_GRPC_PORT: "50063"
      EGOAVATAR_TORCH_THREADS: "2"
    healthcheck:
      test: ["CMD", "python", "-m", "egoavatar.pipeline.healthcheck", "--port", "50063"]
      interval: 10s
      timeout: 5s
      retries: 6

  render:
    <<: *stage
    command: ["python", "services/render/server.py"]
    environment:
      <<: *stage-env
      EGOAVATAR_STAGE: render
      EGOAVATAR_GRPC_PORT: "50064"
    healthcheck:
      test: ["CMD", "python", "-m", "egoavatar.pipeline.healthcheck", "--port", "50064"]
      interval: 10s
      timeout: 5s
      retries: 6

volumes:
  redis-data: {}

networks:
  internal:
    internal: true
