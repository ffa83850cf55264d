# `docker compose up`: the Phoenix services, one container each, built as stages of the root
# Dockerfile (the project is installed once, in its `base` stage). Checkpoints are mounted
# read-only from runs/; the orchestrator writes its correction log to runs/orchestrator.
services:
  simulator:
    build:
      context: .
      target: simulator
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
      target: policy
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

  mpm:
    build:
      context: .
      target: mpm
    image: phoenix/mpm:latest
    ports:
      - "8001:8001"
    volumes:
      - ./runs/mpm/cpu/model:/checkpoint:ro   # the model/ directory written by `phoenix train mpm`
    environment:
      PHOENIX_MPM_BACKEND: "local"          # or "openai" with the three settings below
      PHOENIX_MPM_DECODING: "scored"
      PHOENIX_MPM_THREADS: "1"
      # PHOENIX_MPM_BASE_URL: "http://vllm:8000/v1"
      # PHOENIX_MPM_MODEL: "llava-hf/llava-1.5-7b-hf"
      # PHOENIX_MPM_API_KEY_ENV: "OPENAI_API_KEY"
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8001/healthz"]
      interval: 10s
      timeout: 3s
      start_period: 90s
      retries: 5
    restart: unless-stopped

  mcm:
    build:
      context: .
      target: mcm
    image: phoenix/mcm:latest
    ports:
      - "8002:8002"
    volumes:
      - ./runs/mcm/cpu/model:/checkpoint:ro   # the model/ directory written by `phoenix train mcm`
    environment:
      PHOENIX_MCM_BACKEND: "local"          # or "openai" with the three settings below
      PHOENIX_MCM_DECODING: "scored"
      PHOENIX_MCM_THREADS: "1"
      # PHOENIX_MCM_BASE_URL: "http://vllm:8000/v1"
      # PHOENIX_MCM_MODEL: "llava-hf/llava-1.5-7b-hf"
      # PHOENIX_MCM_API_KEY_ENV: "OPENAI_API_KEY"
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8002/healthz"]
      interval: 10s
      timeout: 3s
      start_period: 90s
      retries: 5
    restart: unless-stopped

  orchestrator:
    build:
      context: .
      target: orchestrator
    image: phoenix/orchestrator:latest
    ports:
      - "8000:8000"
    volumes:
      - ./runs/orchestrator:/runs   # log.sqlite and frames/, one run per start
    environment:
      PHOENIX_SIMULATOR_URL: "http://simulator:8004"
      PHOENIX_POLICY_URL: "http://policy:8003"
      PHOENIX_MPM_URL: "http://mpm:8001"
      PHOENIX_MCM_URL: "http://mcm:8002"
      PHOENIX_ORCHESTRATOR_MAX_EPISODES: "2"
      PHOENIX_ORCHESTRATOR_CHUNK_BUDGET_S: "0.5"
      # PHOENIX_API_KEY: "..."   # the token the four servers were started with, if any
    depends_on:
      simulator:
        condition: service_healthy
      policy:
        condition: service_healthy
      mpm:
        condition: service_healthy
      mcm:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/healthz"]
      interval: 10s
      timeout: 3s
      start_period: 30s
      retries: 5
    restart: unless-stopped
