# The simulated rig of sim.yaml with the policy served by a lerobot PolicyServer on another machine
# (lerobot async inference): observations go out, action chunks come back, and the shield filters
# every action here. docs/remote-policy.md has the set-up.
control:
  rate_hz: 20
arm:
  backend: sim
camera:
  backend: sim
energy: rapl-psys          # reported as unavailable (with the reason) where RAPL cannot be read
workloads:
  # The policy is served by a lerobot PolicyServer (python -m lerobot.async_inference.policy_server
  # --host=127.0.0.1 --port=8080); the shield, the flow tracker and the loop stay on this machine.
  policy:
    device: CPU
    cadence: chunk
    options:
      kind: lerobot-async
      server: "127.0.0.1:8080"     # loopback: reach a GPU machine through an SSH tunnel, or set tls_ca
      policy_type: pi05
      pretrained: lerobot/pi05_base   # a path or a Hugging Face id, as the server machine sees it
      task: "move past the object"
      actions_per_chunk: 50
      chunk_size_threshold: 0.5
      timeout_ms: 2000
      staleness_ms: 1000
      server_device: cuda
  barrier:  {device: CPU, cadence: step}
  flow:     {device: CPU, cadence: stride 5, options: {threads: 1}}   # OpenCV threads in the loop process
  detector: {device: CPU, cadence: reset}
  namer:    {device: CPU, cadence: reset}
shield:
  command_limit: 3.0
  hazard_velocity: true
  guards: [gripper, wrist, forearm_distal, forearm_mid, forearm_proximal, upper_arm]
uncertainty: {}            # defaults: fit radius 10 mm, +20 mm/s of estimate age, at most 30 mm
recovery: {}               # defaults: stall after 10 steps below 25 % progress; detour via the tuck pose
server:
  host: 127.0.0.1
  port: 8000
  token_env: EDGE_RUNTIME_TOKEN   # control endpoints (stop, resume) need this token
