apiVersion: 1
providers:
  - name: egoavatar
    folder: egoavatar
    type: file
    disableDeletion: true
    options:
      path: /var/lib/grafana/dashboards
