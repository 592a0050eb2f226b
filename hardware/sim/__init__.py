"""The simulated SO-101 world (MuJoCo): a real backend for the robot loop and the benchmark."""
