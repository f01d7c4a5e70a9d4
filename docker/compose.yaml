# Plant and companion as two services talking MAVLink over UDP, as on a vehicle (autopilot + onboard
# computer). The plant binds all interfaces inside its container and sends to the companion service;
# the companion listens on 14540 like a PX4 offboard client. Run: docker compose -f docker/compose.yaml up
name: mpcflight

services:
  plant:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: >
      mpcflight-plant --host 0.0.0.0 --remote-host companion
      --offboard-port 14540 --gcs-port 0 --log /app/logs/plant.mcap
    volumes:
      - ../logs:/app/logs

  companion:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: >
      mpcflight run missions/default.yaml --url udpin:0.0.0.0:14540
      --log /app/logs/companion.mcap
    depends_on:
      - plant
    volumes:
      - ../logs:/app/logs
