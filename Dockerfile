# The UltraDP console: the library, the server and the bundled weights, headless (EGL).
FROM python:3.11-slim-bookworm
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/ultradp
COPY pyproject.toml README.md ./
COPY ultradp ultradp
COPY server server
COPY web web
RUN pip install --no-cache-dir . && useradd --system --home-dir /var/lib/ultradp --create-home ultradp
USER ultradp
ENV MUJOCO_GL=egl PYOPENGL_PLATFORM=egl ULTRADP_DATA=/var/lib/ultradp
EXPOSE 8000
CMD ["ultradp", "serve", "--host", "0.0.0.0", "--port", "8000"]
