# The real rig: SO-101 follower on a serial port, external RealSense D455 (aligned depth).
# Backends for it are not in this build yet: `edge-runtime run` says so and exits 2.
control:
  rate_hz: 20
arm:
  backend: so101
  port: /dev/ttyACM0
  id: my_so101_follower
camera:
  backend: d455
  serial: "000000000000"
  width: 640
  height: 480
  fps: 30
energy: rapl-psys
workloads:
  policy:   {device: GPU, cadence: chunk, fallback: [CPU], options: {kind: pi05, config: deployed}}
  detector: {device: GPU, cadence: reset, fallback: [CPU]}
  namer:    {device: GPU, cadence: reset, fallback: [CPU]}
  barrier:  {device: CPU, cadence: step}
  flow:     {device: CPU, cadence: stride 5}
shield:
  command_limit: 3.0
server: {host: 127.0.0.1, port: 8000, token_env: EDGE_RUNTIME_TOKEN}
