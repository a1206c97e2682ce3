# UltraHiT Console. Usage:
#   export ULTRAHIT_TOKEN=$(python3 -c 'import secrets; print(secrets.token_urlsafe(18))')
#   docker compose up --build
# Operator page http://127.0.0.1:8000/  API docs /docs  3-D console http://127.0.0.1:8080/
# The ports are published on the host's loopback only; to reach the console from the lab
# network, change "127.0.0.1:" below to the host address you mean (and keep the token secret).
services:
  console:
    build:
      context: .
      dockerfile: Dockerfile
    image: ultrahit-console:latest
    init: true                 # forwards SIGTERM so the console shuts down cleanly
    stop_grace_period: 20s     # time to release the dataset (an unsaved episode stays journaled)
    restart: unless-stopped
    command: ["ultrahit", "serve", "--host", "0.0.0.0", "--port", "8000", "--viser-port", "8080",
              "--dataset", "/data/datasets/console"]
    ports:
      - "127.0.0.1:8000:8000"  # REST API, /docs, operator page, WebSocket /api/ws
      - "127.0.0.1:8080:8080"  # viser 3-D console
    environment:
      # Control token for motion and recording commands (required here, not generated).
      ULTRAHIT_TOKEN: "${ULTRAHIT_TOKEN:?set ULTRAHIT_TOKEN to the console token}"
    volumes:
      - ./datasets:/data/datasets        # recordings land in ./datasets/console
      - ./checkpoints:/data/checkpoints  # run folders of your own models: add "--run", "/data/checkpoints/NAME" to command (read)
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=3).status != 200)"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 30s
    deploy:
      resources:
        limits:
          memory: 2g           # the console stays under 1.5 GiB resident (bench/soak_console.py)
