# The compose topology grows with the pipeline issue; today it holds the one real dependency
# every stage will share: the Redis that carries the per-frame Redis Streams.
name: egoavatar
services:
  redis:
    image: redis:7.0
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    ports: ["6379:6379"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 2s
      retries: 5
