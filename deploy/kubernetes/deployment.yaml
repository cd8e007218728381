# nhuman: stateless prediction service; scale by replicas (see hpa.yaml).
# The container is the image of the repository's Dockerfile (`nhuman serve`, user 10001).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: nhuman
  labels: {app.kubernetes.io/name: nhuman}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: nhuman}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}
  template:
    metadata:
      labels: {app.kubernetes.io/name: nhuman}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # preStop (5 s) + NHUMAN_SHUTDOWN_GRACE_S (10 s) to finish in-flight requests, with margin.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: nhuman
          image: nhuman:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["nhuman", "serve"]
          env:
            - {name: NHUMAN_HOST, value: "0.0.0.0"}
            - {name: NHUMAN_HTTP_PORT, value: "8000"}
            - {name: NHUMAN_GRPC_PORT, value: "50051"}
            # glibc malloc tuning (service/settings.py GLIBC_MALLOC_ENV); the service runs one torch thread.
            - {name: MALLOC_ARENA_MAX, value: "4"}
            - {name: GLIBC_TUNABLES, value: "glibc.malloc.mmap_threshold=4194304:glibc.malloc.trim_threshold=67108864"}
            - {name: NHUMAN_SHUTDOWN_GRACE_S, value: "10"}
            # One worker per requested CPU: with no CPU limit the node's cores would set the count.
            - {name: NHUMAN_WORKERS, value: "2"}
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
            - {name: grpc, containerPort: 50051, protocol: TCP}
          resources:
            requests: {cpu: "2", memory: 1Gi}
            limits: {memory: 2Gi}
          # Ready once the model is loaded and warmed up; not ready again while draining.
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            initialDelaySeconds: 2
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          # Alive as long as the process answers; loading the model can take a while.
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            initialDelaySeconds: 15
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          startupProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 2
            failureThreshold: 60
          lifecycle:
            # Keep serving while the endpoints controller takes the pod out of the Service,
            # then SIGTERM starts the graceful drain.
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: tmp
          emptyDir: {}
