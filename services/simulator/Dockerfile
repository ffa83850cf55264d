# The simulator service: robosuite + MuJoCo rendering headless through EGL (Mesa).
FROM python:3.11-slim

RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libglib2.0-0 curl \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md ./
COPY phoenix ./phoenix
COPY services ./services
# The CPU build of torch keeps the image small; the simulator does not need a GPU.
RUN pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu "torch==2.13.0" \
 && pip install --no-cache-dir .

ENV MUJOCO_GL=egl \
    PHOENIX_SIM_MAX_SESSIONS=8 \
    PHOENIX_SIM_IDLE_TIMEOUT_S=600 \
    PHOENIX_SIM_PRIVILEGED=0
EXPOSE 8004
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s CMD curl -fsS http://127.0.0.1:8004/healthz || exit 1
CMD ["sh", "-c", "phoenix serve simulator --host 0.0.0.0 --port 8004 --max-sessions $PHOENIX_SIM_MAX_SESSIONS --idle-timeout $PHOENIX_SIM_IDLE_TIMEOUT_S $( [ \"$PHOENIX_SIM_PRIVILEGED\" = 1 ] && echo --privileged )"]
