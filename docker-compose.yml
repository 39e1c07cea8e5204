# ncpdoom as containers: a Zenoh router, the learner, actors and the monitor (docs/deployment.md).
#
#   docker compose up --build               router, learner, 2 actors, monitor
#   docker compose up --scale actor=8       8 actors: ids and seeds come from each container's hostname
#   docker compose exec zenoh wget -qO- http://127.0.0.1:8000/ncpdoom/default/visualization/summary
#                                           the latest summary, from the REST plugin (router's loopback only)
#   http://localhost:8080/                  the monitor's live dashboard
#
#   docker compose --profile remote up --scale actor=0     the paper's split: thin actors (the small
#                                           ncpdoom-actor image), one batched inference service (`infer`)
#
# Where no registry answers (no eclipse/zenoh image): `make images`, then add `-f deploy/compose.local.yml`.
#
# The router requires a login and enforces access rules (deploy/zenoh.json5): create the passwords once,
# outside git, before the first `up`:
#   python3 -m services.security --for-compose secrets      (or: make secrets; stdlib only, no install)
# Each service gets only its own role's password as a compose secret (NCPDOOM_SECRETS moves the folder).
#
# Configuration: deploy/ncpdoom.toml (every service) and NCPDOOM__SECTION__FIELD environment variables.
# tests/system/test_deploy.py validates this file with docker-compose and runs the learner, actor and monitor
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
  environment: &ncpdoom-env
    NCPDOOM__NET__CONNECT: '["tcp/zenoh:7447"]'

services:
  zenoh:
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    init: true
    restart: unless-stopped
    command: ["-c", "/etc/zenoh/zenoh.json5"]
    environment:
      RUST_LOG: ${RUST_LOG:-info}
    secrets:
      - zenoh-users # /run/secrets/zenoh-users: the `name:password` dictionary of deploy/zenoh.json5
    volumes:
      - ./deploy/zenoh.json5:/etc/zenoh/zenoh.json5:ro
    ports:
      # Zenoh (TCP): actors and clients on other machines connect here, on every interface by default.
      # NCPDOOM_ZENOH_PUBLISH=127.0.0.1:7447 publishes it on this host's loopback only. (No host IP by
      # default: an explicit 0.0.0.0 makes podman's netavark write a DNAT rule the host itself cannot use.)
      - "${NCPDOOM_ZENOH_PUBLISH:-7447}:7447"
      # No REST port: the REST plugin (8000) accepts PUT and DELETE from anyone who reaches it, so it
      # listens on the router container's own loopback only (deploy/zenoh.json5); read it with
      # `docker compose exec zenoh wget -qO- URL`, or read the summary with `ncpdoom watch` or on 8080.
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
    environment:
      <<: *ncpdoom-env
      NCPDOOM__NET__USER: learner # the only user the router lets publish weights (ai/**)
      NCPDOOM__NET__PASSWORD_FILE: /run/secrets/learner-password
    secrets: [learner-password]
    volumes:
      - ./deploy/ncpdoom.toml:/etc/ncpdoom/ncpdoom.toml:ro
      - run:/var/lib/ncpdoom/run # checkpoints: a restarted or recreated learner resumes
    stop_grace_period: 60s # SIGTERM: a last checkpoint, then its replay (docs/performance.md: seconds)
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
      timeout: 25s # health waits up to monitor.stale_after_s (10 s) for a heartbeat, after --timeout (5 s)
      retries: 3
      start_period: 60s

  actor: &actor
    <<: *ncpdoom
    # A replica knows nothing but its hostname (the container id): the actor's default id is
    # actor-HOSTNAME-PID (services.bus.process_id), and its games are seeded from a hash of the hostname,
    # so `--scale actor=N` gives N distinct actors with no configuration.
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        exec ncpdoom actor --config /etc/ncpdoom/ncpdoom.toml --inference local
        --seed "$$(uname -n | cksum | cut -d ' ' -f 1)"
    environment:
      <<: *ncpdoom-env
      NCPDOOM__NET__USER: actor # may write only state/** (experience, episodes, observations)
      NCPDOOM__NET__PASSWORD_FILE: /run/secrets/actor-password
    secrets: [actor-password]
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
      timeout: 25s # health waits up to monitor.stale_after_s (10 s) for a heartbeat, after --timeout (5 s)
      retries: 3
      start_period: 60s

  remote-actor:
    # The remote-inference mode (`--profile remote`): thin actors from the small image (no torch, no
    # ncps; the Dockerfile's `actor-thin` target) that only step the game and ask `infer` for each action.
    # `docker compose --profile remote up -d --scale actor=0` runs these instead of the local actors.
    <<: *actor
    image: ncpdoom-actor:latest
    build:
      context: .
      target: actor-thin
      args:
        ZENOH_VERSION: ${ZENOH_VERSION:-1.10.2}
    profiles: [remote]
    command:
      - >-
        exec ncpdoom actor --config /etc/ncpdoom/ncpdoom.toml --inference remote
        --seed "$$(uname -n | cksum | cut -d ' ' -f 1)"

  monitor:
    <<: *ncpdoom
    command: ["monitor", "--config", "/etc/ncpdoom/ncpdoom.toml", "--run-dir", "/var/lib/ncpdoom/run"]
    environment:
      <<: *ncpdoom-env
      NCPDOOM__MONITOR__HTTP_HOST: 0.0.0.0 # the live dashboard, inside the container
      NCPDOOM__NET__USER: monitor # may write only visualization/** (the summary)
      NCPDOOM__NET__PASSWORD_FILE: /run/secrets/monitor-password
    secrets: [monitor-password]
    ports:
      # http://localhost:8080/; NCPDOOM_DASHBOARD_PUBLISH=8080 opens it on every interface.
      - "${NCPDOOM_DASHBOARD_PUBLISH:-127.0.0.1:8080}:8080"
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
      timeout: 25s # health waits up to monitor.stale_after_s (10 s) for a heartbeat, after --timeout (5 s)
      retries: 3
      start_period: 60s

  infer:
    # The remote-inference mode (`--profile remote`, with the `remote-actor` replicas): one batched model
    # for every actor's steps, on the learner's latest weights.
    <<: *ncpdoom
    profiles: [remote]
    command: ["infer", "--config", "/etc/ncpdoom/ncpdoom.toml"]
    environment:
      <<: *ncpdoom-env
      NCPDOOM__NET__USER: infer # answers actions on ai/*/action, builds experience for remote actors
      NCPDOOM__NET__PASSWORD_FILE: /run/secrets/infer-password
    secrets: [infer-password]
    volumes:
      - ./deploy/ncpdoom.toml:/etc/ncpdoom/ncpdoom.toml:ro
    healthcheck:
      test:
        - CMD
        - python
        - -m
        - services.health
        - --config
        - /etc/ncpdoom/ncpdoom.toml
        - --role
        - infer
        - --id
        - infer-0
      interval: 30s
      timeout: 25s # health waits up to monitor.stale_after_s (10 s) for a heartbeat, after --timeout (5 s)
      retries: 3
      start_period: 60s

volumes:
  run:

# Made by `python3 -m services.security --for-compose secrets`; never committed (.gitignore), never in
# the image (.dockerignore). Compose bind-mounts each file at /run/secrets/NAME in the services that list it.
secrets:
  zenoh-users:
    file: ${NCPDOOM_SECRETS:-./secrets}/users
  learner-password:
    file: ${NCPDOOM_SECRETS:-./secrets}/learner.password
  actor-password:
    file: ${NCPDOOM_SECRETS:-./secrets}/actor.password
  monitor-password:
    file: ${NCPDOOM_SECRETS:-./secrets}/monitor.password
  infer-password:
    file: ${NCPDOOM_SECRETS:-./secrets}/infer.password
