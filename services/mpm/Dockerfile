# The motion prediction module (MPM) server. The `local` backend serves a checkpoint mounted
# at /checkpoint (a run directory written by `phoenix train mpm`); the `openai` backend needs
# none and forwards to any OpenAI-compatible MLLM server (vLLM, SGLang, Ollama).
FROM python:3.11-slim

RUN apt-get update \
 && apt-get install -y --no-install-recommends curl \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md ./
COPY phoenix ./phoenix
COPY services ./services
# CPU torch for the `cpu` preset; a GPU image for the `paper` preset would start from a CUDA base.
RUN pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu "torch==2.13.0" \
 && pip install --no-cache-dir .

# Nothing is fetched from a hub at run time.
ENV HF_HUB_OFFLINE=1 \
    TRANSFORMERS_OFFLINE=1 \
    PHOENIX_MPM_BACKEND=local \
    PHOENIX_MPM_CHECKPOINT=/checkpoint \
    PHOENIX_MPM_DECODING=scored \
    PHOENIX_MPM_THREADS=1 \
    PHOENIX_MPM_BASE_URL= \
    PHOENIX_MPM_MODEL= \
    PHOENIX_MPM_API_KEY_ENV= \
    PHOENIX_MPM_TIMEOUT_S=5
EXPOSE 8001
HEALTHCHECK --interval=10s --timeout=3s --start-period=90s CMD curl -fsS http://127.0.0.1:8001/healthz || exit 1
CMD ["sh", "-c", "if [ \"$PHOENIX_MPM_BACKEND\" = openai ]; then exec phoenix serve mpm --host 0.0.0.0 --port 8001 --backend openai --base-url \"$PHOENIX_MPM_BASE_URL\" --model \"$PHOENIX_MPM_MODEL\" --timeout \"$PHOENIX_MPM_TIMEOUT_S\" $( [ -n \"$PHOENIX_MPM_API_KEY_ENV\" ] && echo --api-key-env \"$PHOENIX_MPM_API_KEY_ENV\" ); else exec phoenix serve mpm --host 0.0.0.0 --port 8001 --checkpoint \"$PHOENIX_MPM_CHECKPOINT\" --decoding \"$PHOENIX_MPM_DECODING\" --threads \"$PHOENIX_MPM_THREADS\"; fi"]
