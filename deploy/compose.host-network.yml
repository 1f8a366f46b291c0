# docker-compose.yml on a Docker engine without bridge networking (dockerd --bridge=none,
# as on the machines the test suite runs on): every container on the host's network, so all
# traffic stays on this host's loopback, and "router" names 127.0.0.1.
#
#   docker compose -f docker-compose.yml -f deploy/compose.host-network.yml up
#
# The router then listens on the host's port 7447 itself, which must be free. Agent I of the
# px4 profile shares px4-I's network (and so its host names), as in the main file.

x-host: &host
  network_mode: host
  extra_hosts:
    - "router:127.0.0.1"

services:
  router: *host
  keygen:
    <<: *host
    build:
      context: .
      dockerfile: deploy/Dockerfile
      network: host   # the build's RUN steps too (pip reaches PyPI)
  server-0: *host
  server-1: *host
  server-2: *host
  server-3: *host
  server-4: *host
  server-5: *host
  server-6: *host
  server-7: *host
  server-8: *host
  server-9: *host
  server-10: *host
  server-11: *host
  server-12: *host
  agent-0: *host
  agent-1: *host
  agent-2: *host
  agent-3: *host
  agent-4: *host
  agent-5: *host
  px4-0: *host
  px4-1: *host
  px4-2: *host
  px4-3: *host
  px4-4: *host
  px4-5: *host
