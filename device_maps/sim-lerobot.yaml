# The simulated rig of sim.yaml with a lerobot checkpoint on this machine: the runtime starts
# lerobot's own PolicyServer on 127.0.0.1 (torch stays out of the loop process), supervises it and
# stops it when the run ends; the shield filters every action. docs/remote-policy.md has the details.
# Try it with a random-weight ACT (Python 3.12, lerobot 0.6):
#   python scripts/lerobot_tiny_policy.py --out checkpoints/tiny-act --chunk 20
control:
  rate_hz: 20
arm:
  backend: sim
camera:
  backend: sim
energy: rapl-psys          # reported as unavailable (with the reason) where RAPL cannot be read
workloads:
  policy:
    device: CPU
    cadence: chunk
    options:
      kind: lerobot
      policy_type: act
      pretrained: checkpoints/tiny-act   # a lerobot checkpoint directory (ACT, diffusion, SmolVLA, pi0/pi0.5)
      task: "move past the object"
      actions_per_chunk: 20
      chunk_size_threshold: 0.5
      timeout_ms: 2000
      staleness_ms: 1000
      server_device: cpu
      # python: .venv-lerobot/bin/python   # an interpreter with lerobot 0.6 (default: this one)
  barrier:  {device: CPU, cadence: step}
  flow:     {device: CPU, cadence: stride 5, options: {threads: 1}}
  detector: {device: CPU, cadence: reset}
  namer:    {device: CPU, cadence: reset}
shield:
  command_limit: 3.0
  hazard_velocity: true
  guards: [gripper, wrist, forearm_distal, forearm_mid, forearm_proximal, upper_arm]
uncertainty: {}
recovery: {}
server:
  host: 127.0.0.1
  port: 8000
  token_env: EDGE_RUNTIME_TOKEN   # control endpoints (stop, resume) need this token
