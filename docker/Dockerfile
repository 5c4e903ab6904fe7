# depthpilot: the application image (also the simulator's camera-only mode and sweeps).
#
#   docker build -f docker/Dockerfile -t depthpilot .        # from the repository root
#   docker run --rm depthpilot check missions/obstacle_field.yaml
#   docker run --rm depthpilot sweep missions/obstacle_field.yaml --seeds 0:20 --workers 2 --out /tmp/sweep --json
#
# Every dependency ships as a manylinux wheel (mavsdk 4 bundles libcmavsdk, pyzmq
# bundles libzmq, opencv is the headless build), so the slim image needs no apt packages.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg \
    NUMBA_CACHE_DIR=/opt/depthpilot/.numba

WORKDIR /opt/depthpilot
COPY pyproject.toml README.md ./
COPY app ./app
RUN pip install . && useradd --create-home --uid 1000 pilot
# mission and config files stay beside the installed package: missions name their
# worlds by relative path (worlds/dense_field.yaml)
COPY missions ./missions
COPY config ./config
RUN mkdir -p runs .numba && chown pilot:pilot runs .numba

USER pilot
# compile the planner's and the collision check's loops once, into a cache the
# runtime user owns (numba skips a cache directory it cannot write), so a container
# does not spend its first 15 s compiling
RUN python -c "import app.planning.hybrid, app.planning.apf"
ENTRYPOINT ["depthpilot"]
CMD ["--help"]
