FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY engine engine
COPY service service
COPY worker worker
# The kernels compile into the image's numba cache at build time (engine/warmup.py, every spec path
# and feature combination), so a fresh worker's first job does not spend minutes compiling. numba
# keys the cache on the CPU too: on a host with another CPU model the kernels compile again on the
# first job, as without this step.
ENV NUMBA_CACHE_DIR=/opt/fibredem/numba-cache
RUN pip install --no-cache-dir . && fibredem compile
EXPOSE 8000
