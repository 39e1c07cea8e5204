# The override for a machine that reaches no container registry (this project's own machines):
#
#   make images && make secrets
#   docker-compose -f docker-compose.yml -f deploy/compose.local.yml up -d
#
# It changes only what cannot be had there: the `eclipse/zenoh` router image. The router becomes the
# project's image running its router-mode Python session (`ncpdoom router --zenoh-config`) from the same
# deploy/zenoh.json5, with the same login dictionary and access rules. zenohd's plugins do not exist in
# a Python session, so the REST plugin (HTTP on 8000: curl, SSE) and its metric storages are absent:
# read the summary with `ncpdoom watch` or any Zenoh client on 7447, or the dashboard on 8080.
# Everything else (learner, actors, monitor, infer, volumes, secrets, ports) is docker-compose.yml's.
services:
  zenoh:
    image: ncpdoom:latest
    entrypoint: ["ncpdoom"]
    command: ["router", "--zenoh-config", "/etc/zenoh/zenoh.json5"]
    healthcheck:
      # No REST plugin to ask: the router's Zenoh port answers.
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 3).close()"]
