# depthpilot against PX4 SITL (SIH), the simulator's camera-only mode supplying depth.
#
#   docker compose -f docker/compose.yaml up --build --abort-on-container-exit --exit-code-from app
#
# Networking. PX4 SITL sends MAVLink to localhost only (px4-rc.mavlink: the offboard
# link `-o 14540`, the ground-station link to 14550; no partner IP, no broadcast), so
# whoever listens must share PX4's localhost. camera and app therefore join the px4
# service's network namespace (network_mode: service:px4): inside it 127.0.0.1 is one
# loopback for all three, PX4's 14540 reaches the app's MAVSDK (udpin://0.0.0.0:14540),
# its 14550 reaches the camera, and the camera's ZMQ depth publisher on
# tcp://127.0.0.1:5600 reaches the app. This works on Docker Desktop too, where
# network_mode: host does not. The alternatives: network_mode: host on all three
# (Linux), or separate containers with PX4 told the partners' addresses
# (`mavlink start ... -t <ip>` in a custom px4-rc.mavlink, or `-p` broadcast).
name: depthpilot-sitl

services:
  px4:
    build:
      context: .
      dockerfile: px4-sitl.Dockerfile
    image: depthpilot/px4-sitl-sih:v1.16.0
    tty: true          # PX4's interactive shell exits on a closed stdin
    stdin_open: true

  camera:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: depthpilot:latest
    network_mode: "service:px4"
    depends_on: [px4]
    # the mission file (not only its world) so that random fields keep clear of the
    # mission's start and goal exactly as in `depthpilot run` and the sweeps
    command: ["sim", "camera", "--mavlink", "udpin://0.0.0.0:14550",
              "--world", "missions/obstacle_field.yaml", "--depth", "tcp://127.0.0.1:5600"]

  app:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: depthpilot:latest
    network_mode: "service:px4"
    depends_on: [px4, camera]
    # MAVSDK waits for PX4's heartbeat and arming is retried until PX4 accepts it, so
    # start order is enough; the run's log stays in the container:
    #   docker compose -f docker/compose.yaml cp app:/opt/depthpilot/runs ./runs
    # With --connect a run waits for the operator's arm by default; this is SITL, so
    # --no-wait-arm flies at once (drop it and `docker compose exec app depthpilot arm`
    # to rehearse the operator's go).
    command: ["run", "missions/obstacle_field.yaml", "--connect", "udpin://0.0.0.0:14540",
              "--depth", "tcp://127.0.0.1:5600", "--no-wait-arm", "--json"]

  # a lockstep sweep needs no PX4:
  #   docker compose -f docker/compose.yaml run --rm sweep
  sweep:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: depthpilot:latest
    profiles: [sweep]
    network_mode: none
    command: ["sweep", "missions/obstacle_field.yaml", "--seeds", "0:20", "--planner", "hybrid,apf",
              "--workers", "2", "--camera-scale", "0.5", "--out", "runs/sweep", "--json"]
