# GPU hosts: the learner (and the remote mode's `infer`) on an NVIDIA GPU, the actors on CPUs.
#
#   TORCH_INDEX=https://download.pytorch.org/whl/cu128 \
#     docker compose -f docker-compose.yml -f docker-compose.gpu.yml up --build -d
#
# TORCH_INDEX makes the image's PyTorch a CUDA build (its wheels bring their own CUDA libraries); the
# host needs the NVIDIA driver and the NVIDIA container toolkit. Asking for `cuda` (not `auto`) makes a
# learner that finds no GPU stop with an error instead of training on the CPU unnoticed.
# tests/system/test_deploy.py checks this file merges with docker-compose.yml under `docker-compose config`.

services:
  learner:
    environment:
      NCPDOOM__LEARN__DEVICE: cuda
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  infer:
    environment:
      NCPDOOM__INFER__DEVICE: cuda
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
