# PX4 SITL with SIH (simulation-in-hardware physics inside PX4; no Gazebo, no GPU).
#
# Assumption: PX4 v1.16 and its own Ubuntu 22.04 setup script; the SIH quadrotor
# target `make px4_sitl sihsim_quadx` (airframe 10040). The build takes 10-20 min once.
#
#   docker build -f docker/px4-sitl.Dockerfile -t depthpilot/px4-sitl-sih:v1.16.0 docker
FROM ubuntu:22.04

ARG PX4_VERSION=v1.16.0
ENV DEBIAN_FRONTEND=noninteractive \
    HEADLESS=1

RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates git sudo lsb-release tzdata \
    && rm -rf /var/lib/apt/lists/*
RUN git clone --depth 1 --branch "${PX4_VERSION}" --recurse-submodules --shallow-submodules \
        https://github.com/PX4/PX4-Autopilot.git /px4
WORKDIR /px4
# toolchain for the POSIX target only: no NuttX cross compiler, no simulators
RUN bash ./Tools/setup/ubuntu.sh --no-nuttx --no-sim-tools && rm -rf /var/lib/apt/lists/*
RUN make px4_sitl_default

# PX4's shell reads stdin: run with a tty (compose: tty + stdin_open) or it exits
CMD ["make", "px4_sitl", "sihsim_quadx"]
