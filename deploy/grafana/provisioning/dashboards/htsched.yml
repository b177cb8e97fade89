# Grafana dashboard provider: loads every JSON file under /etc/grafana/dashboards/htsched
# (docker-compose.yml mounts deploy/grafana/dashboards there) into the "htsched" folder.
apiVersion: 1
providers:
  - name: htsched
    folder: htsched
    type: file
    disableDeletion: false
    allowUiUpdates: true       # edits in the UI are kept until the file changes; export to keep them
    updateIntervalSeconds: 30
    options:
      path: /etc/grafana/dashboards/htsched
      foldersFromFilesStructure: false
