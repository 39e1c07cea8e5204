# ncpdoom as containers: a Zenoh router, the learner, actors and the monitor (docs/deployment.md).
#
#   docker compose up --build               router, learner, 2 actors, monitor
#   docker compose up --scale actor=8       8 actors: ids and seeds come from each container's hostname
#   curl http://localhost:8000/ncpdoom/default/visualization/summary        the latest summary
#   http://localhost:8080/                  the monitor's live dashboard
#
# Configuration: deploy/ncpdoom.toml (every service) and NCPDOOM__SECTION__FIELD environment variables.
# tests/test_deploy.py validates this file with docker-compose and runs the learner, actor and monitor
# commands below, with this environment, against a local router standing in for `zenoh`.

x-ncpdoom: &ncpdoom
  image: ncpdoom:latest
  build:
    context: .
    args:
      TORCH_INDEX: ${TORCH_INDEX:-https://download.pytorch.org/whl/cpu}
      ZENOH_VERSION: ${ZENOH_VERSION:-1.10.2}
  init: true # reaps the ViZDoom engine processes and forwards SIGTERM
  restart: unless-stopped
  depends_on:
    - zenoh
  environment:
    NCPDOOM__NET__CONNECT: '["tcp/zenoh:7447"]'

services:
  zenoh:
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    init: true
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/zenoh.json5"]
    environment:
      RUST_LOG: ${RUST_LOG:-info}
    volumes:
      - ./deploy/zenoh.json5:/etc/zenoh/zenoh.json5:ro
    ports:
      # Zenoh (TCP): actors and clients on other machines connect here.
      - "${NCPDOOM_ZENOH_BIND:-0.0.0.0}:7447:7447"
      # REST plugin: metrics over HTTP. It also accepts PUT and DELETE (publishing anything, weights
      # included), so it is published on this host's loopback only unless NCPDOOM_REST_BIND says otherwise.
      - "${NCPDOOM_REST_BIND:-127.0.0.1}:8000:8000"
    healthcheck:
      # The REST plugin answers a query through the router (an empty list until the monitor runs).
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/ncpdoom/*/visualization/summary"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 10s

  learner:
    <<: *ncpdoom
    command: ["learner", "--config", "/etc/ncpdoom/ncpdoom.toml", "--run-dir", "/var/lib/ncpdoom/run"]
    volumes:
      - ./deploy/ncpdoom.toml:/etc/ncpdoom/ncpdoom.toml:ro
      - run:/var/lib/ncpdoom/run # checkpoints: a restarted or recreated learner resumes
    stop_grace_period: 60s # SIGTERM makes it write a last checkpoint
    healthcheck:
      test:
        - CMD
        - python
        - -m
        - services.health
        - --config
        - /etc/ncpdoom/ncpdoom.toml
        - --role
        - learner
        - --id
        - learner
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 60s

  actor:
    <<: *ncpdoom
    # A replica knows nothing but its hostname (the container id): the actor's default id is
    # actor-HOSTNAME-PID (services.bus.process_id), and its games are seeded from a hash of the hostname,
    # so `--scale actor=N` gives N distinct actors with no configuration.
    entrypoint: ["/bin/sh", "-c"]
    command:
      - exec ncpdoom actor --config /etc/ncpdoom/ncpdoom.toml --seed "$$(uname -n | cksum | cut -d ' ' -f 1)"
    volumes:
      - ./deploy/ncpdoom.toml:/etc/ncpdoom/ncpdoom.toml:ro
    deploy:
      replicas: 2
    shm_size: 256m # each ViZDoom game talks to its engine through /dev/shm
    healthcheck:
      test:
        - CMD
        - python
        - -m
        - services.health
        - --config
        - /etc/ncpdoom/ncpdoom.toml
        - --role
        - actor
        - --this-host
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 60s

  monitor:
    <<: *ncpdoom
    command: ["monitor", "--config", "/etc/ncpdoom/ncpdoom.toml", "--run-dir", "/var/lib/ncpdoom/run"]
    environment:
      NCPDOOM__NET__CONNECT: '["tcp/zenoh:7447"]'
      NCPDOOM__MONITOR__HTTP_HOST: 0.0.0.0 # the live dashboard, inside the container
    ports:
      - "${NCPDOOM_DASHBOARD_BIND:-127.0.0.1}:8080:8080" # http://localhost:8080/
    volumes:
      - ./deploy/ncpdoom.toml:/etc/ncpdoom/ncpdoom.toml:ro
      - run:/var/lib/ncpdoom/run # summary.json and episodes.csv (resumed after a restart)
    healthcheck:
      test:
        - CMD
        - python
        - -m
        - services.health
        - --config
        - /etc/ncpdoom/ncpdoom.toml
        - --role
        - monitor
        - --this-host
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 60s

volumes:
  run:
