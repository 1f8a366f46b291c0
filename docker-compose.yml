# swarmshare on one Docker host: a Zenoh router, 13 servers and 6 agents, each its
# own container, talking only through the router. deploy/README.md explains it all.
#
#   docker compose up                   agents fly the built-in vehicles (profile "sim", the
#                                       default set in .env)
#   docker compose --profile px4 up     agents fly 6 PX4 SITL containers through MAVSDK
#   docker compose down -v              stop, and drop the keys and results volumes
#
# On an engine without bridge networking add -f deploy/compose.host-network.yml to each
# command (`make compose-test` flies the mission that way).
#
# Keys are written once by the one-shot keygen service into the "keys" volume, which every
# node mounts read-only; results (nodes/<node>.json, the agents' step logs) land in "results".
#
# Profiles: "sim" and "px4" hold one set of agents each, so exactly one set joins a mission.
# Compose reads the default (COMPOSE_PROFILES=sim) from .env; --profile replaces it.

x-node: &node
  image: swarmshare:0.1.0
  init: true
  # Nodes finish cleanly on SIGINT (as under 'swarmshare run'): results are written on the way out.
  stop_signal: SIGINT
  stop_grace_period: 15s
  volumes:
    - keys:/var/lib/swarmshare/keys:ro
    - results:/var/lib/swarmshare/results
    - ./deploy:/etc/swarmshare:ro
  depends_on: &needs
    keygen:
      condition: service_completed_successfully
    router:
      condition: service_healthy
  healthcheck:
    # Healthy while the node holds an established TCP link (state 01) to the router's port
    # 7447 (0x1D17); /proc/net/tcp is this container's network namespace.
    test: ["CMD-SHELL", "grep -Eq ':[0-9A-F]{4} [0-9A-F]{8}:1D17 01 ' /proc/net/tcp"]
    interval: 10s
    timeout: 3s
    retries: 3
    start_period: 30s

# A crashed server restarts and rejoins; a server exits only when told to.
x-server: &server
  <<: *node
  restart: on-failure

# An agent flies one mission and exits.
x-agent: &agent
  <<: *node
  restart: "no"
  profiles: ["sim"]

# PX4 SITL with its built-in SIH physics: headless, no Gazebo. `px4 -i I` is instance I, whose
# MAVLink API link sends to UDP 14540 + I. The entrypoint points MAVLink at the address of
# host.docker.internal when that resolves (Docker Desktop); pinning it to 127.0.0.1 keeps the
# stream on this container's loopback, which agent-px4-I shares.
# Each instance starts at its own local origin: agent-px4.toml sets vehicle.origin = "start",
# so each agent takes where its vehicle stands as its start slot (deploy/README.md).
x-px4: &px4
  image: px4io/px4-sitl:v1.17.0
  init: true
  restart: "no"
  profiles: ["px4"]
  extra_hosts:
    - "host.docker.internal:127.0.0.1"

x-agent-px4: &agent-px4
  <<: *node
  restart: "no"
  profiles: ["px4"]

services:
  router:
    # The same Zenoh router that `swarmshare run` hosts, from the same image.
    image: swarmshare:0.1.0
    init: true
    command: [router, --listen, tcp/0.0.0.0:7447,
              --zenoh-config, /etc/swarmshare/zenoh/router.json5]
    volumes:
      - ./deploy:/etc/swarmshare:ro
    depends_on:
      keygen:
        condition: service_completed_successfully   # keygen builds the image
    restart: unless-stopped
    healthcheck:
      # Listening (state 0A) on port 7447 (0x1D17).
      test: ["CMD-SHELL", "grep -q ':1D17 00000000:0000 0A ' /proc/net/tcp"]
      interval: 5s
      timeout: 3s
      retries: 6

  keygen:
    image: swarmshare:0.1.0
    build:
      context: .
      dockerfile: deploy/Dockerfile
    # Node keys, roster and mTLS certificates, written on the first start only.
    command: [keygen, --out, /var/lib/swarmshare/keys, --servers, "13", --agents, "6",
              --tls, --if-missing]
    volumes:
      - keys:/var/lib/swarmshare/keys
    restart: "no"

  server-0:
    <<: *server
    command: [server, --id, "0", --config, /etc/swarmshare/server.toml]
  server-1:
    <<: *server
    command: [server, --id, "1", --config, /etc/swarmshare/server.toml]
  server-2:
    <<: *server
    command: [server, --id, "2", --config, /etc/swarmshare/server.toml]
  server-3:
    <<: *server
    command: [server, --id, "3", --config, /etc/swarmshare/server.toml]
  server-4:
    <<: *server
    command: [server, --id, "4", --config, /etc/swarmshare/server.toml]
  server-5:
    <<: *server
    command: [server, --id, "5", --config, /etc/swarmshare/server.toml]
  server-6:
    <<: *server
    command: [server, --id, "6", --config, /etc/swarmshare/server.toml]
  server-7:
    <<: *server
    command: [server, --id, "7", --config, /etc/swarmshare/server.toml]
  server-8:
    <<: *server
    command: [server, --id, "8", --config, /etc/swarmshare/server.toml]
  server-9:
    <<: *server
    command: [server, --id, "9", --config, /etc/swarmshare/server.toml]
  server-10:
    <<: *server
    command: [server, --id, "10", --config, /etc/swarmshare/server.toml]
  server-11:
    <<: *server
    command: [server, --id, "11", --config, /etc/swarmshare/server.toml]
  server-12:
    <<: *server
    command: [server, --id, "12", --config, /etc/swarmshare/server.toml]

  agent-0:
    <<: *agent
    command: [agent, --id, "0", --config, /etc/swarmshare/agent.toml]
  agent-1:
    <<: *agent
    command: [agent, --id, "1", --config, /etc/swarmshare/agent.toml]
  agent-2:
    <<: *agent
    command: [agent, --id, "2", --config, /etc/swarmshare/agent.toml]
  agent-3:
    <<: *agent
    command: [agent, --id, "3", --config, /etc/swarmshare/agent.toml]
  agent-4:
    <<: *agent
    command: [agent, --id, "4", --config, /etc/swarmshare/agent.toml]
  agent-5:
    <<: *agent
    command: [agent, --id, "5", --config, /etc/swarmshare/agent.toml]

  px4-0:
    <<: *px4
    command: ["-i", "0"]
  px4-1:
    <<: *px4
    command: ["-i", "1"]
  px4-2:
    <<: *px4
    command: ["-i", "2"]
  px4-3:
    <<: *px4
    command: ["-i", "3"]
  px4-4:
    <<: *px4
    command: ["-i", "4"]
  px4-5:
    <<: *px4
    command: ["-i", "5"]

  # Agent I in PX4 instance I's network namespace: MAVSDK listens on udpin 14540 + I
  # (deploy/agent-px4.toml), exactly where that instance sends.
  agent-px4-0:
    <<: *agent-px4
    network_mode: "service:px4-0"
    depends_on: {<<: *needs, px4-0: {condition: service_started}}
    command: [agent, --id, "0", --config, /etc/swarmshare/agent-px4.toml]
  agent-px4-1:
    <<: *agent-px4
    network_mode: "service:px4-1"
    depends_on: {<<: *needs, px4-1: {condition: service_started}}
    command: [agent, --id, "1", --config, /etc/swarmshare/agent-px4.toml]
  agent-px4-2:
    <<: *agent-px4
    network_mode: "service:px4-2"
    depends_on: {<<: *needs, px4-2: {condition: service_started}}
    command: [agent, --id, "2", --config, /etc/swarmshare/agent-px4.toml]
  agent-px4-3:
    <<: *agent-px4
    network_mode: "service:px4-3"
    depends_on: {<<: *needs, px4-3: {condition: service_started}}
    command: [agent, --id, "3", --config, /etc/swarmshare/agent-px4.toml]
  agent-px4-4:
    <<: *agent-px4
    network_mode: "service:px4-4"
    depends_on: {<<: *needs, px4-4: {condition: service_started}}
    command: [agent, --id, "4", --config, /etc/swarmshare/agent-px4.toml]
  agent-px4-5:
    <<: *agent-px4
    network_mode: "service:px4-5"
    depends_on: {<<: *needs, px4-5: {condition: service_started}}
    command: [agent, --id, "5", --config, /etc/swarmshare/agent-px4.toml]

volumes:
  keys:
  results:
