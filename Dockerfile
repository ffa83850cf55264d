# Every Phoenix service image, as stages of one build: `base` installs the project once and each
# service stage adds only its own system packages, environment and command. docker-compose.yml
# picks a stage with `target:`; by hand: `docker build --target policy -t phoenix/policy .`
FROM python:3.11-slim AS base
RUN apt-get update \
 && apt-get install -y --no-install-recommends curl \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY phoenix ./phoenix
COPY services ./services
COPY orchestrator ./orchestrator
# The CPU build of torch keeps the images small; the `paper` presets would start from a CUDA base.
RUN pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu "torch==2.13.0" \
 && pip install --no-cache-dir .
# Nothing is fetched from a hub at run time: models come from mounted checkpoints.
ENV HF_HUB_OFFLINE=1 \
    TRANSFORMERS_OFFLINE=1

# The simulator: robosuite + MuJoCo rendering headless through EGL (Mesa).
# Every server binds 0.0.0.0 inside its container: set PHOENIX_AUTH_TOKEN_ENV to the name of a
# variable holding a bearer token (then every route but /healthz needs it), else it runs --insecure.
FROM base AS simulator
RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*
ENV MUJOCO_GL=egl \
    PHOENIX_SIM_MAX_SESSIONS=8 \
    PHOENIX_SIM_IDLE_TIMEOUT_S=600 \
    PHOENIX_SIM_PRIVILEGED=0
EXPOSE 8004
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s CMD curl -fsS http://127.0.0.1:8004/healthz || exit 1
CMD ["sh", "-c", "phoenix serve simulator --host 0.0.0.0 --port 8004 $( [ -n \"$PHOENIX_AUTH_TOKEN_ENV\" ] && echo --auth-token-env \"$PHOENIX_AUTH_TOKEN_ENV\" || echo --insecure ) --max-sessions $PHOENIX_SIM_MAX_SESSIONS --idle-timeout $PHOENIX_SIM_IDLE_TIMEOUT_S $( [ \"$PHOENIX_SIM_PRIVILEGED\" = 1 ] && echo --privileged )"]

# The policy: a checkpoint directory from `phoenix train policy`, mounted at /checkpoint.
FROM base AS policy
ENV PHOENIX_POLICY_CHECKPOINT=/checkpoint \
    PHOENIX_POLICY_MAX_SESSIONS=64 \
    PHOENIX_POLICY_IDLE_TIMEOUT_S=600 \
    PHOENIX_POLICY_THREADS=1
EXPOSE 8003
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s CMD curl -fsS http://127.0.0.1:8003/healthz || exit 1
CMD ["sh", "-c", "phoenix serve policy --host 0.0.0.0 --port 8003 $( [ -n \"$PHOENIX_AUTH_TOKEN_ENV\" ] && echo --auth-token-env \"$PHOENIX_AUTH_TOKEN_ENV\" || echo --insecure ) --checkpoint $PHOENIX_POLICY_CHECKPOINT --max-sessions $PHOENIX_POLICY_MAX_SESSIONS --idle-timeout $PHOENIX_POLICY_IDLE_TIMEOUT_S --threads $PHOENIX_POLICY_THREADS"]

# The MPM: `local` serves a model directory from `phoenix train mpm` mounted at /checkpoint;
# `openai` needs none and forwards to any OpenAI-compatible MLLM server (vLLM, SGLang, Ollama).
FROM base AS mpm
ENV PHOENIX_MPM_BACKEND=local \
    PHOENIX_MPM_CHECKPOINT=/checkpoint \
    PHOENIX_MPM_DECODING=scored \
    PHOENIX_MPM_THREADS=1 \
    PHOENIX_MPM_BASE_URL= \
    PHOENIX_MPM_MODEL= \
    PHOENIX_MPM_API_KEY_ENV= \
    PHOENIX_MPM_TIMEOUT_S=5
EXPOSE 8001
HEALTHCHECK --interval=10s --timeout=3s --start-period=90s CMD curl -fsS http://127.0.0.1:8001/healthz || exit 1
CMD ["sh", "-c", "if [ \"$PHOENIX_MPM_BACKEND\" = openai ]; then exec phoenix serve mpm --host 0.0.0.0 --port 8001 $( [ -n \"$PHOENIX_AUTH_TOKEN_ENV\" ] && echo --auth-token-env \"$PHOENIX_AUTH_TOKEN_ENV\" || echo --insecure ) --backend openai --base-url \"$PHOENIX_MPM_BASE_URL\" --model \"$PHOENIX_MPM_MODEL\" --timeout \"$PHOENIX_MPM_TIMEOUT_S\" $( [ -n \"$PHOENIX_MPM_API_KEY_ENV\" ] && echo --api-key-env \"$PHOENIX_MPM_API_KEY_ENV\" ); else exec phoenix serve mpm --host 0.0.0.0 --port 8001 $( [ -n \"$PHOENIX_AUTH_TOKEN_ENV\" ] && echo --auth-token-env \"$PHOENIX_AUTH_TOKEN_ENV\" || echo --insecure ) --checkpoint \"$PHOENIX_MPM_CHECKPOINT\" --decoding \"$PHOENIX_MPM_DECODING\" --threads \"$PHOENIX_MPM_THREADS\"; fi"]

# The MCM: `local` serves a model directory from `phoenix train mcm` mounted at /checkpoint;
# `openai` asks any OpenAI-compatible MLLM server the same two turns.
FROM base AS mcm
ENV PHOENIX_MCM_BACKEND=local \
    PHOENIX_MCM_CHECKPOINT=/checkpoint \
    PHOENIX_MCM_DECODING=scored \
    PHOENIX_MCM_THREADS=1 \
    PHOENIX_MCM_BASE_URL= \
    PHOENIX_MCM_MODEL= \
    PHOENIX_MCM_API_KEY_ENV= \
    PHOENIX_MCM_TIMEOUT_S=5
EXPOSE 8002
HEALTHCHECK --interval=10s --timeout=3s --start-period=90s CMD curl -fsS http://127.0.0.1:8002/healthz || exit 1
CMD ["sh", "-c", "if [ \"$PHOENIX_MCM_BACKEND\" = openai ]; then exec phoenix serve mcm --host 0.0.0.0 --port 8002 $( [ -n \"$PHOENIX_AUTH_TOKEN_ENV\" ] && echo --auth-token-env \"$PHOENIX_AUTH_TOKEN_ENV\" || echo --insecure ) --backend openai --base-url \"$PHOENIX_MCM_BASE_URL\" --model \"$PHOENIX_MCM_MODEL\" --timeout \"$PHOENIX_MCM_TIMEOUT_S\" $( [ -n \"$PHOENIX_MCM_API_KEY_ENV\" ] && echo --api-key-env \"$PHOENIX_MCM_API_KEY_ENV\" ); else exec phoenix serve mcm --host 0.0.0.0 --port 8002 $( [ -n \"$PHOENIX_AUTH_TOKEN_ENV\" ] && echo --auth-token-env \"$PHOENIX_AUTH_TOKEN_ENV\" || echo --insecure ) --checkpoint \"$PHOENIX_MCM_CHECKPOINT\" --decoding \"$PHOENIX_MCM_DECODING\" --threads \"$PHOENIX_MCM_THREADS\"; fi"]

# The orchestrator: episodes against the simulator and control sessions for robots, over HTTP
# only (no torch or robosuite in use); the servers' URLs come from PHOENIX_{SIMULATOR,POLICY,MPM,MCM}_URL
# and the correction log goes to /runs.
FROM base AS orchestrator
ENV PHOENIX_ORCHESTRATOR_RUN_DIR=/runs \
    PHOENIX_ORCHESTRATOR_MAX_EPISODES=2 \
    PHOENIX_ORCHESTRATOR_CHUNK_BUDGET_S=0.5
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s CMD curl -fsS http://127.0.0.1:8000/healthz || exit 1
CMD ["sh", "-c", "phoenix serve orchestrator --host 0.0.0.0 --port 8000 $( [ -n \"$PHOENIX_AUTH_TOKEN_ENV\" ] && echo --auth-token-env \"$PHOENIX_AUTH_TOKEN_ENV\" || echo --insecure ) --run-dir \"$PHOENIX_ORCHESTRATOR_RUN_DIR\""]
