# Prometheus scrape config for edge-runtime robots (the Grafana dashboard next to this file
# reads these series). Each robot serves /metrics on its device map's server.host:server.port;
# bind it to an address the Prometheus host can reach (server.host: 0.0.0.0, or --host).
global:
  scrape_interval: 5s
scrape_configs:
  - job_name: edge-runtime
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:8000"]  # one entry per robot: "arm-1.lan:8000", ...
