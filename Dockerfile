# One image for the API, the workers and the one-shot migration (docker-compose.yml).
FROM python:3.11-slim
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1
WORKDIR /app
# curl for the health checks of docker-compose.yml
RUN apt-get update && apt-get install -y --no-install-recommends curl libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
COPY pyproject.toml README.md ./
COPY core core
COPY server server
COPY client_sim client_sim
COPY models models
COPY nutrient_db nutrient_db
COPY bench bench
COPY alembic.ini ./
RUN pip install .
RUN useradd --create-home foodvol && mkdir -p /data && chown foodvol /data
USER foodvol
ENV FOODVOL_DATA_DIR=/data FOODVOL_MODEL_PATH=/app/models/foodseg.onnx
EXPOSE 8000
CMD ["foodvol", "serve", "--host", "0.0.0.0", "--port", "8000"]
