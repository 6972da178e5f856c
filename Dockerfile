FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY engine engine
COPY service service
COPY worker worker
RUN pip install --no-cache-dir . && python -c "import engine"
ENV NUMBA_CACHE_DIR=/tmp/numba-cache
EXPOSE 8000
