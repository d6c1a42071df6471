# HumanEgo service image: the Prefect server, workers and the inbox watcher all run from it.
#   CPU (default):  docker build -f docker/Dockerfile -t humanego .
#   CUDA:           docker build -f docker/Dockerfile --build-arg TORCH_VARIANT=cu128 -t humanego:cuda .
# (run the CUDA image with `--gpus all`, or the compose file's gpu profile).
FROM python:3.11-slim-bookworm

ARG TORCH_VARIANT=cpu
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    PREFECT_SERVER_ANALYTICS_ENABLED=false \
    HUMANEGO_DATA_DIR=/data

# EGL (Mesa) for MuJoCo's offscreen renderer, libusb for open3d.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0 libegl1 libegl-mesa0 libgl1-mesa-dri \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# torch first, from the index of the chosen variant: PyPI's default torch is a CUDA build.
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/${TORCH_VARIANT}
COPY requirements.lock pyproject.toml README.md ./
COPY flows flows
COPY tasks tasks
COPY storage storage
COPY schemas schemas
COPY sim_eval sim_eval
# The s3 extra: HUMANEGO_DATA_DIR may be an s3:// URL (docker/README.md).
RUN pip install --no-cache-dir -c requirements.lock '.[s3]'

VOLUME ["/data"]
EXPOSE 4200
CMD ["humanego", "serve", "--host", "0.0.0.0"]
