# The CUDA image on one NVIDIA GPU, on top of compose.yaml:
#   docker compose -f deploy/compose.yaml -f deploy/compose.gpu.yaml up --build
services:
  geco:
    build:
      args:
        VARIANT: cuda
    image: geco-serve:0.1.0-cuda
    environment:
      GECO_DEVICE: cuda
      GECO_MAX_BATCH_SIZE: "64"
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
