# The edge-runtime image: the robot loop, OpenVINO on CPU/GPU, the SO-101 (lerobot's Feetech bus)
# and the RealSense D455. Build: docker build -t edge-runtime .
# Run on the rig (README, "Real robot"):
#   docker run --rm -it --network host \
#     --device /dev/ttyACM0 \                 # the SO-101's USB serial adapter
#     --device /dev/dri \                     # the iGPU (OpenVINO GPU plugin)
#     --device /dev/accel \                   # the NPU (needs the host's NPU driver, see below)
#     --device-cgroup-rule 'c 81:* rmw' --device-cgroup-rule 'c 189:* rmw' -v /dev:/dev \   # D455 (USB, V4L2)
#     -v ~/.cache/huggingface/lerobot:/root/.cache/huggingface/lerobot \   # arm calibration
#     -v "$PWD/exports:/app/exports" -v "$PWD/hardware/calibration:/app/hardware/calibration" \
#     edge-runtime run --device-map device_maps/so101-d455.yaml
FROM python:3.12-slim-bookworm

# Intel GPU compute runtime (OpenCL ICD, what OpenVINO's GPU plugin uses) and the Level Zero
# loader, from Debian. The NPU's user-space driver (intel/linux-npu-driver) is published only as
# .deb files on GitHub, not in a package registry, so it is not in this image.
# libgl1/libglib2.0-0: OpenCV; libusb-1.0-0: librealsense; libegl1: MuJoCo's headless renderer.
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        intel-opencl-icd=22.43.* ocl-icd-libopencl1=2.3.* libze1=1.8.* \
        libgl1=1.6.* libegl1=1.6.* libglib2.0-0=2.74.* libusb-1.0-0=2:1.0.* \
    && rm -rf /var/lib/apt/lists/*

ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 MUJOCO_GL=egl
WORKDIR /app

# torch (for lerobot's motor bus) from PyTorch's CPU index: the CUDA build would add ~4 GB.
RUN pip install --index-url https://download.pytorch.org/whl/cpu "torch==2.11.*"

COPY pyproject.toml README.md bounded_yaml.py ./
COPY edge_runtime ./edge_runtime
COPY hardware ./hardware
COPY profiling ./profiling
COPY device_maps ./device_maps
# Then the shield's numba kernels into numba's cache beside the modules, once, at build time: a
# container's first run starts in seconds instead of compiling them.
RUN pip install -e ".[openvino,robot]" \
    && edge-runtime compile

ENTRYPOINT ["edge-runtime"]
# The status server binds 127.0.0.1, as everywhere: publish it on purpose, with
# `docker run --network host ...`, or `... run --host 0.0.0.0` behind a firewall and a token.
CMD ["run", "--device-map", "device_maps/sim.yaml"]
