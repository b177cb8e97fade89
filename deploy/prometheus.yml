global:
  scrape_interval: 5s
scrape_configs:
  - job_name: htsched
    static_configs:
      - targets: ["htsched:8080"]
