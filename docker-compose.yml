# `docker compose up`: the Phoenix services. The MPM, MCM and orchestrator join as
# their issues land; each service is its own container with a healthcheck.
services:
  simulator:
    build:
      context: .
      dockerfile: services/simulator/Dockerfile
    image: phoenix/simulator:latest
    ports:
      - "8004:8004"
    environment:
      PHOENIX_SIM_MAX_SESSIONS: "8"
      PHOENIX_SIM_IDLE_TIMEOUT_S: "600"
      PHOENIX_SIM_PRIVILEGED: "1"   # the scripted corrector reads task phases; set 0 for external clients only
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8004/healthz"]
      interval: 10s
      timeout: 3s
      start_period: 60s
      retries: 5
    restart: unless-stopped

  policy:
    build:
      context: .
      dockerfile: services/policy/Dockerfile
    image: phoenix/policy:latest
    ports:
      - "8003:8003"
    volumes:
      - ./runs/policy/cpu:/checkpoint:ro   # a directory written by `phoenix train policy`
    environment:
      PHOENIX_POLICY_MAX_SESSIONS: "64"
      PHOENIX_POLICY_THREADS: "2"
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8003/healthz"]
      interval: 10s
      timeout: 3s
      start_period: 60s
      retries: 5
    restart: unless-stopped
