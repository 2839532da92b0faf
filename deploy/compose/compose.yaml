# A single-box fleet stack: the exogate server, a Zenoh router, Prometheus with exogate's rules,
# and Grafana with the exogate dashboard. See docs/DEPLOY.md ("Secure defaults", "Compose").
#
# Secure by default: TLS on both exogate ports, mTLS for the devices (each device's certificate
# must name its device id), the admin token guarding writes and reads (EXOGATE_PROTECT_READ:
# /metrics, /v1/ reads, the dashboard), all of them compose secrets read from ./secrets/ (git- and
# build-ignored), and every port published on 127.0.0.1 only. Set EXOGATE_PUBLISH_ADDR /
# ZENOH_PUBLISH_ADDR (e.g. 0.0.0.0) to let exoskeletons and subscribers on the network in (the
# Zenoh router here has no TLS or authentication: keep 7447 on a trusted network).
#
# A lab CA, the server certificate and one client certificate per device, from this directory
# (OpenSSL 1.1.1 or 3.x; keep ca.key offline once the devices have their certificates):
#   mkdir -m 0700 secrets && cd secrets
#   openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 825 \
#     -keyout ca.key -out ca.crt -subj "/CN=exogate lab CA" \
#     -addext basicConstraints=critical,CA:TRUE -addext keyUsage=critical,keyCertSign,cRLSign
#   printf 'subjectAltName=DNS:exogate,DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth\nbasicConstraints=CA:FALSE\n' > server.ext
#   openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -keyout server.key \
#     -subj /CN=exogate -out server.csr
#   openssl x509 -req -in server.csr -CA ca.crt -CAkey ca.key -CAcreateserial -days 825 \
#     -extfile server.ext -out server.crt
#   mkdir -p devices && for id in exo-001 exo-002 exo-003 exo-004; do   # CN and SAN = device id
#     printf 'subjectAltName=DNS:%s\nextendedKeyUsage=clientAuth\nbasicConstraints=CA:FALSE\n' "$id" > "$id.ext"
#     openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -keyout "devices/$id.key" \
#       -subj "/CN=$id" -out "$id.csr"
#     openssl x509 -req -in "$id.csr" -CA ca.crt -CAkey ca.key -CAcreateserial -days 825 \
#       -extfile "$id.ext" -out "devices/$id.pem"
#   done
#   openssl rand -hex 32 > admin-token
#   chmod 0644 server.key admin-token   # the 0700 directory keeps other host users out; inside, the
#   cd ..                               # containers (uid 10001, Prometheus 65534) read them
#   docker compose up --build -d        # or: podman compose up --build -d
# Add the server's LAN name or address to subjectAltName when devices connect from the network.
# Devices: exo-sim fleet --server 127.0.0.1:50051 --tls-ca secrets/ca.crt --tls-identity-dir secrets/devices
# Metrics: curl --cacert secrets/ca.crt -H "authorization: Bearer $(cat secrets/admin-token)" https://127.0.0.1:8080/metrics
#
# A lab without a PKI (docs/DEPLOY.md, "A lab without a PKI", says what each gives up):
#   - TLS without device certificates: a self-signed server certificate that the clients pin
#     (their CA file is server.crt itself):
#       openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 825 \
#         -keyout server.key -out server.crt -subj /CN=exogate \
#         -addext subjectAltName=DNS:exogate,DNS:localhost,IP:127.0.0.1 \
#         -addext basicConstraints=critical,CA:FALSE -addext extendedKeyUsage=serverAuth
#     then delete EXOGATE_TLS_CLIENT_CA and the client-ca secret below, and point the server-ca
#     secret's file at ./secrets/server.crt.
#   - plaintext on a private network: also delete EXOGATE_TLS_CERT / EXOGATE_TLS_KEY and the
#     tls-cert, tls-key and server-ca secrets, and in prometheus.yml set scheme: http and drop
#     tls_config. Keep the admin token and EXOGATE_PROTECT_READ either way.
# Grafana: http://127.0.0.1:3000/ (admin / $GRAFANA_ADMIN_PASSWORD, default admin), Prometheus:
# http://127.0.0.1:9090/, exogate: grpc 127.0.0.1:50051, dashboard https://127.0.0.1:8080/ (with
# protect-read it needs the authorization header: a browser alone cannot send it).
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
      # Every secret is a file (compose secrets under /run/secrets/), never a value here.
      EXOGATE_ADMIN_TOKEN_FILE: /run/secrets/admin-token
      EXOGATE_PROTECT_READ: "true"
      # TLS variables, not flags: the image's HEALTHCHECK reads EXOGATE_TLS_CERT.
      EXOGATE_TLS_CERT: /run/secrets/tls-cert
      EXOGATE_TLS_KEY: /run/secrets/tls-key
      EXOGATE_TLS_CLIENT_CA: /run/secrets/client-ca
      EXOGATE_WATCH_INTERVAL_S: "30"
    volumes:
      - ./exogate-zenoh.json5:/etc/exogate/zenoh.json5:ro
    secrets:
      - admin-token
      - tls-cert
      - tls-key
      - client-ca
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
    # /metrics needs the admin token and TLS (prometheus.yml): the token and the server's CA.
    secrets:
      - admin-token
      - server-ca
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

# Files under ./secrets/ (made by the commands at the top; git- and build-ignored).
secrets:
  admin-token:
    file: ./secrets/admin-token
  tls-cert:
    file: ./secrets/server.crt
  tls-key:
    file: ./secrets/server.key
  # The CA of the devices' client certificates (mTLS).
  client-ca:
    file: ./secrets/ca.crt
  # The CA that signed the server certificate, for Prometheus (here the same lab CA).
  server-ca:
    file: ./secrets/ca.crt

volumes:
  prometheus-data:
  grafana-data:
