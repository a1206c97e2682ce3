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

  # Jobs of generate, views, trials, table1, dagger and stop-refit as tasks on Dask (docs/cluster.md).
  # Not started by a plain `docker compose up`; start them, N workers, with
  #   docker compose up -d scheduler worker --scale worker=N
  # and send jobs from the console's container (or any machine that reaches the scheduler):
  #   docker compose exec console ultrahit table1 --cluster tcp://scheduler:8786 --out /data/datasets/t1 ...
  # and the console's scripted trials: POST /api/trials with "cluster": "tcp://scheduler:8786".
  # Paths a job names (run folders, report folders) must be the same on every container: the
  # volumes below are the console's.
  scheduler:
    image: ultrahit-console:latest
    build:
      context: .
      dockerfile: Dockerfile
    profiles: ["cluster"]
    init: true
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]
    ports:
      - "127.0.0.1:8786:8786"  # the CLI on the host: --cluster tcp://127.0.0.1:8786
    environment:
      DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES: "3"  # a job may lose 3 workers and still finish
  worker:
    image: ultrahit-console:latest
    profiles: ["cluster"]
    init: true
    depends_on: [scheduler]
    # one simulation per process: one single-threaded worker per container, scaled with --scale
    command: ["dask", "worker", "tcp://scheduler:8786", "--nworkers", "1", "--nthreads", "1", "--no-dashboard"]
    volumes:
      - ./datasets:/data/datasets
      - ./checkpoints:/data/checkpoints
    deploy:
      resources:
        limits:
          memory: 3g           # one scan's environment, policy and frames
