# MVSA as it is deployed: one zenohd router, one edge agent per camera host (here the three
# simulated cameras of one onion-sorting world) and the fusion server, all Zenoh clients of the
# router over TCP with multicast scouting off (containers have no multicast).
#
#   bash docker/build.sh                                   # the images, from the workspace
#   docker-compose -f docker/docker-compose.yml up -d      # or `docker compose` where it exists
#   target/debug/mvsa get -m client -e tcp/127.0.0.1:7447 --no-multicast-scouting -s mvsa/status
#
# MVSA_ROUTER_PORT picks the router's port on the host (127.0.0.1 only; default 7447).
# Format 2.4: the newest that docker-compose 1.x and `docker compose` both read with
# healthchecks, start_period and depends_on conditions.
version: "2.4"

# Same --domain, --seed and --epoch-ns on every camera host: one world, each host rendering only
# its own camera. Every agent keeps retrying the router, so start order does not matter.
x-edge-agent: &edge-agent
  image: mvsa/edge-agent:local
  restart: unless-stopped
  stop_grace_period: 5s
  depends_on:
    router:
      condition: service_started
  environment:
    RUST_LOG: "info,zenoh=warn"
    NO_COLOR: "1"

x-health: &health
  interval: 2s
  timeout: 6s
  retries: 3
  start_period: 10s

services:
  router:
    image: mvsa/router:local
    command: [-l, "tcp/0.0.0.0:7447", --no-multicast-scouting]
    # zenohd installs no signal handler, and as PID 1 it would ignore SIGTERM: docker's init
    # (tini) runs it as its child, so `docker stop` ends it at once instead of after the grace.
    init: true
    restart: unless-stopped
    ports:
      - "127.0.0.1:${MVSA_ROUTER_PORT:-7447}:7447"
    environment:
      RUST_LOG: "info,zenoh=warn"
      NO_COLOR: "1"
    healthcheck:
      <<: *health
      # A client session that reaches a router.
      test: [CMD, mvsa, health, -o, "3000", -m, client, -e, "tcp/127.0.0.1:7447", --no-multicast-scouting]

  cam-front:
    <<: *edge-agent
    command: [--camera, front, --source, sim, --domain, onion_sorting, --seed, "7", --epoch-ns, "0",
              -m, client, -e, "tcp/router:7447", --no-multicast-scouting]
    healthcheck:
      <<: *health
      # The host's liveliness token, as the fusion server sees it through the router.
      test: [CMD, mvsa, health, --camera, front, -o, "3000", -m, client, -e, "tcp/router:7447", --no-multicast-scouting]

  cam-side:
    <<: *edge-agent
    command: [--camera, side, --source, sim, --domain, onion_sorting, --seed, "7", --epoch-ns, "0",
              -m, client, -e, "tcp/router:7447", --no-multicast-scouting]
    healthcheck:
      <<: *health
      test: [CMD, mvsa, health, --camera, side, -o, "3000", -m, client, -e, "tcp/router:7447", --no-multicast-scouting]

  cam-top:
    <<: *edge-agent
    command: [--camera, top, --source, sim, --domain, onion_sorting, --seed, "7", --epoch-ns, "0",
              -m, client, -e, "tcp/router:7447", --no-multicast-scouting]
    healthcheck:
      <<: *health
      test: [CMD, mvsa, health, --camera, top, -o, "3000", -m, client, -e, "tcp/router:7447", --no-multicast-scouting]

  fusion:
    image: mvsa/fusion-server:local
    command: [--domain, onion_sorting, --models, /models/onion_sorting, --data-dir, /data,
              -m, client, -e, "tcp/router:7447", --no-multicast-scouting]
    restart: unless-stopped
    stop_grace_period: 10s
    depends_on:
      router:
        condition: service_started
    volumes:
      # The trajectory store: survives restarts and `down` (not `down -v`).
      - fusion-data:/data
    environment:
      RUST_LOG: "info,zenoh=warn"
      NO_COLOR: "1"
    healthcheck:
      <<: *health
      # The fusion server's status queryable answers.
      test: [CMD, mvsa, health, -q, mvsa/status, -o, "3000", -m, client, -e, "tcp/router:7447", --no-multicast-scouting]

volumes:
  fusion-data:
