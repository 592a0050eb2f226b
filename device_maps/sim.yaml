# Default: simulated SO-101 and RGB-D camera, every workload on the CPU. This is the `deployed`
# configuration of `edge-runtime evaluate`: fit + flow, the hazard-velocity term, the hazard's
# uncertainty margin, stall recovery with a planned way around, and the chunk pass (which predicts
# stalls, so that the planner starts before the arm stops).
control:
  rate_hz: 20
arm:
  backend: sim
camera:
  backend: sim
energy: rapl-psys          # reported as unavailable (with the reason) where RAPL cannot be read
workloads:
  policy:   {device: CPU, cadence: chunk, options: {kind: scripted, chunk: 10}}
  barrier:  {device: CPU, cadence: step}
  flow:     {device: CPU, cadence: stride 5, options: {threads: 1}}   # OpenCV threads in the loop process
  detector: {device: CPU, cadence: reset, options: {max_hazards: 2}}   # up to 2 hazards, each fitted and tracked
  namer:    {device: CPU, cadence: reset}
shield:
  command_limit: 3.0
  hazard_velocity: true
  guards: [gripper, wrist, forearm_distal, forearm_mid, forearm_proximal, upper_arm]
uncertainty: {}            # defaults: fit radius 10 mm, growing at the speed bound (0.5 m/s once stale); hold past 150 mm
recovery: {}               # defaults: stall after 10 steps below 25 % progress
planner: {}                # the detour is planned with OMPL (tuck pose if no path); docs/benchmark.md
chunk_pass: {}             # correct each chunk before it runs, predict stalls (docs/shield.md, "The chunk pass")
server:
  host: 127.0.0.1
  port: 8000
  token_env: EDGE_RUNTIME_TOKEN   # control endpoints (stop, resume) need this token
