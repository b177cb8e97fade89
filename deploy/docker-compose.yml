# htsched beside a trainer, with Prometheus (scrapes and alerting rules) and Grafana (the
# provisioned htsched dashboard). See deploy/README.md.
#   docker compose -f deploy/docker-compose.yml up --build
# htsched http://127.0.0.1:8080 · Prometheus http://127.0.0.1:9090 · Grafana http://127.0.0.1:3000
# Only the htsched image is built (from ../Dockerfile); Prometheus and Grafana are pulled by name.
services:
  htsched:
    image: htsched:local
    build:
      context: ..
      dockerfile: Dockerfile
    environment:
      HTSCHED_LOG__JSON: "true"
      HTSCHED_LIMITS__MAX_SESSIONS: "1000"
    volumes:
      - ./htsched.toml:/etc/htsched/htsched.toml:ro
      - htsched-data:/var/lib/htsched
    command: ["serve", "--config", "/etc/htsched/htsched.toml"]
    ports:
      - "127.0.0.1:8080:8080"
    stop_grace_period: 20s
    # The image's HEALTHCHECK probes GET /healthz with curl.

  prometheus:
    image: prom/prometheus:v2.53.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
      - --web.enable-lifecycle          # POST /-/reload after editing the rules
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/alerts.yml:/etc/prometheus/rules/alerts.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    depends_on: [htsched]

  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_SECURITY_ADMIN_USER: admin
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/htsched/htsched.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/etc/grafana/dashboards/htsched:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on: [prometheus]

  # Your trainer: point it at http://htsched:8080.
  # trainer:
  #   image: your-trainer
  #   environment:
  #     HTSCHED_URL: http://htsched:8080

volumes:
  htsched-data: {}
  prometheus-data: {}
  grafana-data: {}
