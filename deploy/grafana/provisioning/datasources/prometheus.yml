# Grafana datasource for the compose stack: the Prometheus service of docker-compose.yml.
# The dashboard (dashboards/htsched.json) defaults to this datasource's uid.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: htsched-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s        # = scrape_interval of deploy/prometheus.yml ($__rate_interval uses it)
      httpMethod: POST
