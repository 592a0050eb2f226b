# The real rig: SO-101 follower on a serial port, external RealSense D455 (depth aligned to color),
# a wrist camera, pi0.5 and Grounding DINO on the laptop's iGPU. README: "Real robot".
control:
  rate_hz: 20
arm:
  backend: so101
  port: /dev/ttyACM0              # `lerobot-find-port` tells which
  id: my_so101_follower           # lerobot calibration: ~/.cache/huggingface/lerobot/calibration/robots/so101_follower/<id>.json
  max_step_deg: 4.0               # per command (80 deg/s at 20 Hz)
  hold_s: 0.25                    # a silent servo: hold this long, then torque off
camera:
  backend: d455
  serial: "000000000000"          # `rs-enumerate-devices -s`, or the error line of `edge-runtime run`
  width: 640
  height: 480
  fps: 30
  extrinsics: hardware/calibration/d455_extrinsics.yaml   # written by `edge-runtime calibrate extrinsics`
  wrist: /dev/video4              # the wrist camera (a UVC device), for the policy
energy: rapl-psys
workloads:
  policy:   {device: GPU, cadence: chunk, fallback: [CPU], options: {kind: pi05, export: exports/pi05-deployed, task: "pick up the cube and place it in the bowl", steps: 5}}
  detector: {device: GPU, cadence: reset, fallback: [CPU], options: {model_dir: exports/grounding-dino}}
  namer:    {device: CPU, cadence: reset, options: {phrase: "glass"}}
  barrier:  {device: CPU, cadence: step}
  flow:     {device: CPU, cadence: stride 5}
shield:
  command_limit: 3.0
server: {host: 127.0.0.1, port: 8000, token_env: EDGE_RUNTIME_TOKEN}
