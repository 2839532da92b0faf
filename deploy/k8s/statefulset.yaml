# The fleet: N gate servers ("boxes"), one per node, each addressable on its own through the
# headless Service (service-headless.yaml):
#   exogate-0.exogate-headless.exogate.svc.cluster.local:50051, exogate-1..., ...
# Devices get the whole list and pick their box by a sticky hash of their device id; when a box
# goes, its devices fail over to the next box of their order (docs/DEPLOY.md, "Multi-box fleet").
# Every replica runs the same image (the same bundled models, seeded below) and mounts the same
# routing ConfigMap; `deploy/check-fleet-models.py` says when the boxes disagree anyway.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: exogate
  labels:
    app.kubernetes.io/name: exogate
spec:
  replicas: 3
  # The stable pod names (exogate-0, -1, ...) are the addresses the devices are given.
  serviceName: exogate-headless
  # The boxes are independent: start and replace them in parallel, not one after the other.
  podManagementPolicy: Parallel
  updateStrategy:
    type: RollingUpdate
    rollingUpdate:
      # One box at a time: its devices fail over to the others meanwhile.
      maxUnavailable: 1
  # A box only counts as up after its readiness (models loaded) held this long.
  minReadySeconds: 10
  selector:
    matchLabels:
      app.kubernetes.io/name: exogate
  template:
    metadata:
      labels:
        app.kubernetes.io/name: exogate
      annotations:
        # /metrics is behind TLS and the admin token (EXOGATE_PROTECT_READ): a scrape job needs
        # the token and the CA, see deploy/prometheus/kubernetes.yml.
        prometheus.io/scrape: "true"
        prometheus.io/scheme: https
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # One box per node: two replicas on one node would fail together. With fewer schedulable
      # nodes than replicas the rest stay Pending (say so rather than share a node).
      affinity:
        podAntiAffinity:
          requiredDuringSchedulingIgnoredDuringExecution:
            - labelSelector:
                matchLabels:
                  app.kubernetes.io/name: exogate
              topologyKey: kubernetes.io/hostname
      # SIGTERM drains the streams (--drain-s, 5 s by default) before the pod goes.
      terminationGracePeriodSeconds: 20
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      initContainers:
        # Seeds the model repository volume with the image's bundled models: every replica runs
        # the same image (pin it by digest), so every box loads the same bundles. To publish
        # bundles without a new image, replace the emptyDir below with one ReadOnlyMany volume
        # that every replica mounts (NFS, a ReadOnlyMany PVC, ...) and drop this container.
        - name: seed-models
          image: exogate
          imagePullPolicy: IfNotPresent
          command: ["/bin/sh", "-c", "cp -R /models/. /repository/"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /repository
          resources:
            requests:
              cpu: 100m
              memory: 32Mi
            limits:
              cpu: 500m
              memory: 64Mi
      containers:
        - name: exogate
          image: exogate
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          env:
            - name: EXOGATE_REPOSITORY
              value: /models
            - name: EXOGATE_GRPC_ADDR
              value: 0.0.0.0:50051
            - name: EXOGATE_HTTP_ADDR
              value: 0.0.0.0:8080
            # The pod name (exogate-0, ...): each box's Zenoh keys (exogate/<server-id>/...) and
            # Prometheus' server_id label.
            - name: EXOGATE_SERVER_ID
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: EXOGATE_ROUTING
              value: /etc/exogate/routing/routing.toml
            # Secure defaults (docs/DEPLOY.md, "Secure defaults"): every secret is a file from a
            # Secret volume, never a value here. The admin token guards the writes and, with
            # EXOGATE_PROTECT_READ, the reads too (/metrics, /v1/ reads, the dashboard; /live and
            # /ready stay open for the probes).
            - name: EXOGATE_ADMIN_TOKEN_FILE
              value: /run/secrets/exogate/admin/admin-token
            - name: EXOGATE_PROTECT_READ
              value: "true"
            # TLS on both ports from the kubernetes.io/tls Secret exogate-tls.
            - name: EXOGATE_TLS_CERT
              value: /run/secrets/exogate/tls/tls.crt
            - name: EXOGATE_TLS_KEY
              value: /run/secrets/exogate/tls/tls.key
            # mTLS for the devices: a stream's Open.device_id must be named by its client
            # certificate (CN or SAN), signed by this CA. For a fleet without device certificates,
            # drop this variable and the devices-ca volume: then any client can stream under any
            # device id (docs/DEPLOY.md).
            - name: EXOGATE_TLS_CLIENT_CA
              value: /run/secrets/exogate/devices-ca/ca.crt
            - name: EXOGATE_WATCH_INTERVAL_S
              value: "30"
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: http
              containerPort: 8080
              protocol: TCP
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          # The HTTP port speaks TLS (the kubelet does not verify the certificate); /live and /ready
          # need no token. /ready is 503 until the models are loaded (and while draining or when a
          # model's inference keeps failing): an unready box leaves the headless Service's DNS, so
          # devices fail over from it and the rolling update waits for it.
          readinessProbe:
            httpGet:
              path: /ready
              port: http
              scheme: HTTPS
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /live
              port: http
              scheme: HTTPS
            initialDelaySeconds: 5
            periodSeconds: 10
            failureThreshold: 3
          # Requests = limits in whole CPUs: Guaranteed QoS; with the kubelet's static CPU manager
          # the pod gets exclusive cores (no CFS throttling inside a 5.7 ms control period).
          resources:
            requests:
              cpu: "2"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
            - name: routing
              mountPath: /etc/exogate/routing
              readOnly: true
            - name: admin-token
              mountPath: /run/secrets/exogate/admin
              readOnly: true
            - name: tls
              mountPath: /run/secrets/exogate/tls
              readOnly: true
            - name: devices-ca
              mountPath: /run/secrets/exogate/devices-ca
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: models
          emptyDir:
            sizeLimit: 256Mi
        - name: routing
          configMap:
            name: exogate-routing
        # The Secrets are not part of the kustomization: create them first (docs/DEPLOY.md,
        # secret.example.yaml). Without one the pod does not start (no optional: true): the server
        # never comes up in plaintext or without its token by accident. The server reads the
        # files at start: after rotating one, `kubectl -n exogate rollout restart statefulset/exogate`.
        #   kubectl -n exogate create secret generic exogate-admin-token --from-file=admin-token=./admin-token
        - name: admin-token
          secret:
            secretName: exogate-admin-token
            defaultMode: 0440
        #   kubectl -n exogate create secret tls exogate-tls --cert=server.crt --key=server.key
        - name: tls
          secret:
            secretName: exogate-tls
            defaultMode: 0440
        #   kubectl -n exogate create secret generic exogate-devices-ca --from-file=ca.crt=./devices-ca.crt
        - name: devices-ca
          secret:
            secretName: exogate-devices-ca
            defaultMode: 0444
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 16Mi
