# `docker compose up`: the Phoenix services. The policy, MPM, MCM and orchestrator join as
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
