# The policy service: a motion-conditioned diffusion policy checkpoint behind FastAPI, on the CPU.
# The checkpoint (a directory from `phoenix train policy`) is mounted at /checkpoint.
FROM python:3.11-slim

RUN apt-get update \
 && apt-get install -y --no-install-recommends curl \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md ./
COPY phoenix ./phoenix
COPY services ./services
# The CPU build of torch keeps the image small; a 4-action chunk of the cpu preset takes milliseconds.
RUN pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu "torch==2.13.0" \
 && pip install --no-cache-dir .

ENV PHOENIX_POLICY_CHECKPOINT=/checkpoint \
    PHOENIX_POLICY_MAX_SESSIONS=64 \
    PHOENIX_POLICY_IDLE_TIMEOUT_S=600 \
    PHOENIX_POLICY_THREADS=1 \
    HF_HUB_OFFLINE=1
EXPOSE 8003
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s CMD curl -fsS http://127.0.0.1:8003/healthz || exit 1
CMD ["sh", "-c", "phoenix serve policy --host 0.0.0.0 --port 8003 --checkpoint $PHOENIX_POLICY_CHECKPOINT --max-sessions $PHOENIX_POLICY_MAX_SESSIONS --idle-timeout $PHOENIX_POLICY_IDLE_TIMEOUT_S --threads $PHOENIX_POLICY_THREADS"]
