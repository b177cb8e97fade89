# Three htsched replicas, each with its own volume for server.data_dir. A pod keeps its name
# (htsched-0, -1, -2) and its volume across restarts and rescheduling, so its sessions come back
# from its own write-ahead log. Scaling up adds a replica to the ingress's hash ring: about 1/N
# of the session ids then route to the new pod, where they are unknown (404) until their clients
# re-create them (README, "Sharded replicas").
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: htsched
  labels:
    app.kubernetes.io/name: htsched
spec:
  serviceName: htsched-replicas
  replicas: 3
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app.kubernetes.io/name: htsched
  template:
    metadata:
      labels:
        app.kubernetes.io/name: htsched
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001          # the Dockerfile's `htsched` user
        fsGroup: 10001            # so the volume is writable by it
      terminationGracePeriodSeconds: 30   # > server.shutdown_grace_ms (10 s)
      containers:
        - name: htsched
          image: htsched:latest   # built from the repository's Dockerfile
          imagePullPolicy: IfNotPresent
          args: ["serve", "--config", "/etc/htsched/htsched.toml"]
          ports:
            - name: http
              containerPort: 8080
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            failureThreshold: 3
          startupProbe:           # recovery replays the log before the port answers
            httpGet: {path: /healthz, port: http}
            periodSeconds: 2
            failureThreshold: 150
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {memory: 4Gi}
          volumeMounts:
            - name: data
              mountPath: /var/lib/htsched
            - name: config
              mountPath: /etc/htsched
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: htsched-config
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 10Gi
