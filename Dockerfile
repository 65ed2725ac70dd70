# One image for every rigfit service: api (the gateway), trainer, broker and renderer. docker-compose.yml
# picks each one's command; settings come from RIGFIT_<FLAG> environment variables (CONTRACT.md).
#
#   docker build -t rigfit .
#   docker run --rm rigfit rigfit --help
#
# Build args: PIP_EXTRA_ARGS is passed to pip (for instance an extra index with CPU-only torch wheels, which
# makes the image several GB smaller: the render workers and trainers here need no CUDA).
FROM python:3.11-slim-bookworm

# The shared libraries bpy (Blender as a Python module) loads, and Mesa for its headless OpenGL / EGL.
RUN apt-get update \
 && apt-get install -y --no-install-recommends \
      libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libglx-mesa0 libgbm1 \
      libx11-6 libxext6 libxi6 libxfixes3 libxrender1 libxxf86vm1 libxkbcommon0 libsm6 libice6 libxcb1 \
 && rm -rf /var/lib/apt/lists/*

ARG PIP_EXTRA_ARGS=""
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/rigfit \
    PATH=/opt/rigfit/bin:$PATH

# The four packages with the pinned versions of constraints.txt (as scripts/install.sh, not editable).
WORKDIR /src
COPY constraints.txt ./
COPY proto ./proto
COPY services ./services
RUN python -m venv /opt/rigfit \
 && pip install -c constraints.txt $PIP_EXTRA_ARGS ./proto ./services/renderer ./services/trainer ./services/api \
 && rm -rf /src \
 && rigfit --version \
 && python -c "import bpy, rigfit_renderer.engine" >/dev/null

# Run as a plain user; /data (the shared data directory) and /cache (render workers' rigs) belong to it, so
# named volumes mounted there start out writable.
RUN useradd --create-home --uid 1000 --shell /usr/sbin/nologin rigfit \
 && mkdir -p /data /cache \
 && chown rigfit:rigfit /data /cache
USER rigfit
WORKDIR /home/rigfit
ENV RIGFIT_DATA=/data

EXPOSE 8000 5555
CMD ["rigfit", "--help"]
