# The whole system on one Docker network: Zenoh router, virtual vehicle, controller daemon
# (with its learner thread) and the Rerun web viewer. Services find each other by name.
# The bus is TLS only, mutual, with access control by certificate (docker/zenoh-router.json5):
#   docker/make-certs.sh docker/certs dfav1      # once: CA, router, vehicle, ground certs
#   docker compose -f docker/compose.yaml up --build
# then open http://localhost:${DFAV_VIEWER_WEB_PORT:-9090} and fly with dfav-gcs against
# udp port ${DFAV_GROUND_PORT:-14580}.
name: dfav

x-dfav: &dfav
  image: dfav:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
  restart: unless-stopped

services:
  zenoh:
    image: eclipse/zenoh:1.5.1
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - "./zenoh-router.json5:/etc/zenoh/router.json5:ro"
      - "./certs:/certs:ro"
    ports:
      - "${DFAV_ZENOH_PORT:-7447}:7447"

  sim:
    <<: *dfav
    command: ["dfav-sim", "run", "--clock", "realtime", "--case", "${DFAV_CASE:-3}",
              "--seed", "${DFAV_SEED:-0}", "--bind", "0.0.0.0:14560", "--peer", "fc:14561"]

  fc:
    <<: *dfav
    depends_on: [sim, zenoh]
    command: ["dfav-fc", "run", "--clock", "realtime", "--controller", "${DFAV_CONTROLLER:-learned-dob}",
              "--vehicle-bind", "0.0.0.0:14561", "--vehicle", "sim:14560",
              "--ground-bind", "0.0.0.0:14580", "--vehicle-id", "${DFAV_VEHICLE_ID:-dfav1}",
              "--zenoh-mode", "client", "--zenoh-connect", "tls/zenoh:7447",
              "--zenoh-set", "transport/link/tls/root_ca_certificate=\"/certs/ca.pem\"",
              "--zenoh-set", "transport/link/tls/connect_certificate=\"/certs/${DFAV_VEHICLE_ID:-dfav1}.pem\"",
              "--zenoh-set", "transport/link/tls/connect_private_key=\"/certs/${DFAV_VEHICLE_ID:-dfav1}.key\"",
              "--zenoh-set", "transport/link/tls/enable_mtls=true",
              "--rt-priority", "${DFAV_RT_PRIORITY:-20}"]
    # The control thread under SCHED_FIFO (dfav_fc/adapters/sched.py): the image runs as
    # a non-root user, whom RLIMIT_RTPRIO allows up to this priority. Where the kernel
    # gives containers no real-time runtime (cgroup v1 with RT group scheduling) the
    # daemon says "real-time priority refused" and runs on ordinary scheduling.
    ulimits:
      rtprio: 20
    volumes:
      - "./certs:/certs:ro"
    ports:
      - "${DFAV_GROUND_PORT:-14580}:14580/udp"

  viewer:
    <<: *dfav
    depends_on: [zenoh]
    command: ["dfav-gcs", "view", "--serve", "--bind", "0.0.0.0", "--web-port", "9090",
              "--grpc-port", "9876", "--zenoh-mode", "client", "--zenoh-connect", "tls/zenoh:7447",
              "--zenoh-set", "transport/link/tls/root_ca_certificate=\"/certs/ca.pem\"",
              "--zenoh-set", "transport/link/tls/connect_certificate=\"/certs/gcs.pem\"",
              "--zenoh-set", "transport/link/tls/connect_private_key=\"/certs/gcs.key\"",
              "--zenoh-set", "transport/link/tls/enable_mtls=true"]
    volumes:
      - "./certs:/certs:ro"
    ports:
      - "${DFAV_VIEWER_WEB_PORT:-9090}:9090"
      - "${DFAV_VIEWER_GRPC_PORT:-9876}:9876"
