# RiskMap planning service: stateless replicas of the image built from docker/Dockerfile.
#   kubectl apply -f deploy/k8s/          (docs/deploy.md: image, probes, sizing, scaling)
# Replace `image:` with your registry's riskmap:TAG. Optional API key:
#   kubectl create secret generic riskmap-api-key --from-literal=api-key=...
apiVersion: apps/v1
kind: Deployment
metadata:
  name: riskmap
  labels:
    app.kubernetes.io/name: riskmap
    app.kubernetes.io/component: planner
spec:
  replicas: 2 # the HPA (hpa.yaml) owns the count once applied
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: riskmap
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0 # a new pod must pass /readyz (warm) before an old one goes
  template:
    metadata:
      labels:
        app.kubernetes.io/name: riskmap
        app.kubernetes.io/component: planner
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 30 # >= RISKMAP_LAME_DUCK_S + RISKMAP_GRACEFUL_SHUTDOWN_S
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001 # the image's riskmap user
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: riskmap
      containers:
        - name: riskmap
          image: riskmap:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          env:
            - name: RISKMAP_HOST
              value: 0.0.0.0
            - name: RISKMAP_PORT
              value: "8000"
            # One uvicorn worker per requested core, one inference/BLAS thread per worker:
            # raise RISKMAP_WORKERS together with requests.cpu (docs/deploy.md, "Scaling out").
            - name: RISKMAP_WORKERS
              value: "1"
            - name: RISKMAP_THREADS
              value: "1"
            - name: RISKMAP_CONCURRENCY_LIMIT # plans in flight per worker, then 503 + Retry-After
              value: "4"
            - name: RISKMAP_BUDGET_MS
              value: "100"
            # SIGTERM: /readyz 503 and still serving for the lame duck (the endpoints drop the
            # pod), then no new connections and the plans in flight drained within the graceful
            # bound; 5 + 20 s fit terminationGracePeriodSeconds (30) with 5 s to spare
            - name: RISKMAP_LAME_DUCK_S
              value: "5"
            - name: RISKMAP_GRACEFUL_SHUTDOWN_S
              value: "20"
            # slow clients: a body must arrive within 5 s (408), headers within 5 s
            - name: RISKMAP_BODY_TIMEOUT_S
              value: "5"
            - name: RISKMAP_MAX_CONNECTIONS # per worker; uvicorn answers 503 beyond
              value: "64"
            - name: RISKMAP_API_KEY # unset (open) unless the secret exists
              valueFrom:
                secretKeyRef:
                  name: riskmap-api-key
                  key: api-key
                  optional: true
          # Measured (podman, this image, 1 worker, 8 clients in flight): RSS about 160 MB,
          # about 1 core busy. Limit 2 cores: the event loop and up to 4 planning threads.
          resources:
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 1Gi
          # Start-up: model load (sha256 of every manifest file, ONNX session) before uvicorn
          # listens; /healthz answers from then on. Allow up to 2 min before liveness counts.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 60
          # Ready once the warm-up plans are done (503 before, if the warm-up failed, and from
          # SIGTERM on).
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          # /healthz fails once the warm-up failed: the pod is restarted rather than left
          # NotReady; an overloaded pod (503 on plans) stays alive.
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp # the service writes nothing; a scratch /tmp for libraries that expect one
          emptyDir:
            sizeLimit: 64Mi
