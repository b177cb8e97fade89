# Prometheus for the compose stack (docker-compose.yml): scrapes htsched and evaluates the
# alerting rules of deploy/prometheus/alerts.yml, mounted at /etc/prometheus/rules/.
global:
  scrape_interval: 5s        # Grafana's datasource uses the same `timeInterval` (keep them equal)
  evaluation_interval: 15s   # how often the alert expressions are evaluated
rule_files:
  - /etc/prometheus/rules/alerts.yml
# No Alertmanager in the stack: alerts show in Prometheus (/alerts) and Grafana. To route
# notifications, add one here:
# alerting:
#   alertmanagers:
#     - static_configs:
#         - targets: ["alertmanager:9093"]
scrape_configs:
  - job_name: htsched        # HTSchedDown selects up{job="htsched"}
    static_configs:
      - targets: ["htsched:8080"]
