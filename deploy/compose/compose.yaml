# A single-box fleet stack: the exogate server, a Zenoh router, Prometheus with exogate's rules,
# and Grafana with the exogate dashboard. From this directory:
#   (umask 022; openssl rand -hex 32 > admin-token)      # the admin token (git-ignored here)
#   docker compose up --build -d                          # or: podman compose up --build -d
# Ports are published on 127.0.0.1 only; set EXOGATE_PUBLISH_ADDR / ZENOH_PUBLISH_ADDR (e.g.
# 0.0.0.0) to let exoskeletons and subscribers on the network in. Grafana: http://127.0.0.1:3000/
# (admin / $GRAFANA_ADMIN_PASSWORD, default admin), Prometheus: http://127.0.0.1:9090/,
# exogate: grpc 127.0.0.1:50051, dashboard http://127.0.0.1:8080/. See docs/DEPLOY.md.
name: exogate

services:
  exogate:
    build:
      context: ../..
      dockerfile: deploy/container/Containerfile
    image: localhost/exogate:latest
    environment:
      EXOGATE_SERVER_ID: compose
      # A client of the zenohd service (replaces the image's listening peer).
      EXOGATE_ZENOH_CONFIG: /etc/exogate/zenoh.json5
      EXOGATE_ADMIN_TOKEN_FILE: /run/secrets/admin-token
      EXOGATE_WATCH_INTERVAL_S: "30"
    volumes:
      - ./exogate-zenoh.json5:/etc/exogate/zenoh.json5:ro
    secrets:
      - admin-token
    ports:
      - "${EXOGATE_PUBLISH_ADDR:-127.0.0.1}:50051:50051"
      - "${EXOGATE_PUBLISH_ADDR:-127.0.0.1}:8080:8080"
    depends_on:
      - zenohd
    # The Zenoh client gives up after 30 s without the router: start again until it is there.
    restart: unless-stopped
    read_only: true
    tmpfs:
      - /tmp
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true
    stop_grace_period: 15s

  zenohd:
    image: docker.io/eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ../zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "${ZENOH_PUBLISH_ADDR:-127.0.0.1}:7447:7447"
    init: true
    restart: unless-stopped

  prometheus:
    image: docker.io/prom/prometheus:v2.53.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ../prometheus/rules.yml:/etc/prometheus/rules.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      - exogate
    restart: unless-stopped

  grafana:
    image: docker.io/grafana/grafana-oss:11.1.0
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_USERS_ALLOW_SIGN_UP: "false"
    volumes:
      - ./grafana-datasource.yml:/etc/grafana/provisioning/datasources/prometheus.yml:ro
      - ../grafana/provisioning/dashboards/exogate.yml:/etc/grafana/provisioning/dashboards/exogate.yml:ro
      - ../grafana/dashboards:/var/lib/grafana/dashboards/exogate:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

secrets:
  admin-token:
    file: ./admin-token

volumes:
  prometheus-data:
  grafana-data:
