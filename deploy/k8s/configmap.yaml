# The service's config, mounted read-only at /etc/htsched/htsched.toml in every replica.
# Every key not set here keeps its embedded default (see deploy/htsched.toml for all of them).
apiVersion: v1
kind: ConfigMap
metadata:
  name: htsched-config
  labels:
    app.kubernetes.io/name: htsched
data:
  htsched.toml: |
    [server]
    bind = "0.0.0.0:8080"
    # Each replica's own volume (the StatefulSet's volumeClaimTemplate `data`).
    data_dir = "/var/lib/htsched"

    [storage]
    fsync = "interval"
    fsync_interval_ms = 100

    [certify]
    # Only htsched-0 receives certificates (Service htsched-certificates); one worker was
    # measured to be enough (deploy/nginx/README.md, "Certificates").
    workers = 1
    queue_capacity = 8

    [log]
    json = true
