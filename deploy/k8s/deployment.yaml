apiVersion: apps/v1
kind: Deployment
metadata:
  name: exogate
  labels:
    app.kubernetes.io/name: exogate
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: exogate
  template:
    metadata:
      labels:
        app.kubernetes.io/name: exogate
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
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
        # Seeds the model repository volume with the image's bundled models. Replace the emptyDir
        # below with a volume you publish bundles to (a ReadOnlyMany PVC, NFS...) and drop this.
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
            - name: EXOGATE_SERVER_ID
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: EXOGATE_ROUTING
              value: /etc/exogate/routing/routing.toml
            - name: EXOGATE_ADMIN_TOKEN_FILE
              value: /run/secrets/exogate/admin-token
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
          readinessProbe:
            httpGet:
              path: /ready
              port: http
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /live
              port: http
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
              mountPath: /run/secrets/exogate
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
        # Create it first (docs/DEPLOY.md):
        #   kubectl -n exogate create secret generic exogate-admin-token --from-file=admin-token=./admin-token
        - name: admin-token
          secret:
            secretName: exogate-admin-token
            defaultMode: 0440
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 16Mi
