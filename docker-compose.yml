# The whole system: a Zenoh router, the server joined to it, and rollout workers for each paper task.
#
#   docker compose up --build                        one worker per task
#   CARTPOLE_WORKERS=4 ARM_WORKERS=2 docker compose up --build
#
# Workers reach the server through the router (Zenoh); the server also serves HTTP on port 8080, with
# its studies in the named volume mboa-data. A worker's liveliness token tells the server at once when it
# is gone, and its running trial is handed to the next ask; its unacknowledged tells wait in the named
# volume mboa-spool. tests/test_compose.py runs these same commands as processes (there is no container
# engine on the CI machines).
#
# This file is for one machine: the router and the server's HTTP port are published on the host's
# loopback only, and nothing is authenticated. For a network, use the secured router of deploy/zenoh and a
# token file (docs/security.md).

x-worker: &worker
  image: mboa:latest
  restart: unless-stopped
  depends_on:
    server:
      condition: service_healthy
  volumes:
    - mboa-spool:/home/mboa/.local/state

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "127.0.0.1:7447:7447"

  server:
    build: .
    image: mboa:latest
    restart: unless-stopped
    depends_on:
      - zenohd
    command:
      - serve
      - --storage
      - sqlite:////data/mboa.db
      - --http
      - 0.0.0.0:8080
      - --zenoh-connect
      - tcp/zenohd:7447
      # 0.0.0.0 and zenohd inside the compose network only: the ports are published on the host's
      # loopback. To expose them, give a token file instead (--token-file; docs/security.md).
      - --insecure-no-auth
    ports:
      - "127.0.0.1:8080:8080"
    volumes:
      - mboa-data:/data
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/healthz', timeout=2)"]
      interval: 5s
      timeout: 3s
      retries: 12

  cartpole-worker:
    <<: *worker
    command: ["worker", "--task", "cartpole", "--study", "cartpole", "--create", "--zenoh", "tcp/zenohd:7447"]
    deploy:
      replicas: ${CARTPOLE_WORKERS:-1}

  mountain-car-worker:
    <<: *worker
    command: ["worker", "--task", "mountain_car", "--study", "mountain-car", "--create", "--zenoh", "tcp/zenohd:7447"]
    deploy:
      replicas: ${MOUNTAIN_CAR_WORKERS:-1}

  arm-worker:
    <<: *worker
    command: ["worker", "--task", "arm", "--study", "arm", "--create", "--zenoh", "tcp/zenohd:7447"]
    deploy:
      replicas: ${ARM_WORKERS:-1}

  acrobot-worker:
    <<: *worker
    command: ["worker", "--task", "acrobot", "--study", "acrobot", "--create", "--zenoh", "tcp/zenohd:7447"]
    deploy:
      replicas: ${ACROBOT_WORKERS:-1}

volumes:
  mboa-data:
  mboa-spool:
