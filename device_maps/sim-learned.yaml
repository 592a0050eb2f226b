# The simulated rig of sim.yaml (the `deployed` shield: fit + flow, velocity term, uncertainty,
# the planned way around, the chunk pass) driven by a policy learned in simulation: the
# goal-conditioned ACT that scripts/train_sim_policy.py trained on scripted demonstrations (4 MB,
# committed in checkpoints/sim-act). The run serves it with lerobot's own PolicyServer on 127.0.0.1
# (Python 3.12, lerobot 0.6: pip install -e '.[train]'); each episode's goal joints go to it in
# the state. docs/benchmark.md ("A learned policy") has how it was trained and what it does.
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
      pretrained: checkpoints/sim-act   # relative to where the run starts (the repository's root)
      task: "reach the goal"
      actions_per_chunk: 20
      chunk_size_threshold: 0.5
      timeout_ms: 2000
      staleness_ms: 1000
      server_device: cpu
      # python: .venv-lerobot/bin/python   # an interpreter with lerobot 0.6 (default: this one)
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
