# Render clips on the trainer host's NVIDIA GPU (EGL on the NVIDIA driver):
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up --scale trainer=4
# Needs the NVIDIA Container Toolkit on the host.
services:
  trainer:
    environment:
      MUJOCO_GL: egl
      NVIDIA_DRIVER_CAPABILITIES: compute,utility,graphics
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
