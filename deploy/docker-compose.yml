# htsched beside a trainer, with Prometheus scraping its metrics.
# `docker compose -f deploy/docker-compose.yml up --build`
services:
  htsched:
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

  prometheus:
    image: prom/prometheus:v2.53.0
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "127.0.0.1:9090:9090"
    depends_on: [htsched]

  # Your trainer: point it at http://htsched:8080.
  # trainer:
  #   image: your-trainer
  #   environment:
  #     HTSCHED_URL: http://htsched:8080

volumes:
  htsched-data: {}
