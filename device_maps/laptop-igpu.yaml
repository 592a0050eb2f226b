# The paper's deployed mapping on a Core Ultra laptop: policy, detector and namer on the
# integrated GPU; barrier and optical flow on the CPU (each is shorter than a GPU dispatch).
control:
  rate_hz: 20
arm:
  backend: sim
camera:
  backend: sim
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
