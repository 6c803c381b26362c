# synth-api and synth-worker: the job API and the RQ workers (no torch).
# The base image is a tag: pin it by digest (python:3.11-slim@sha256:...) where the registry can be asked.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
RUN useradd --system --uid 10001 --create-home --home-dir /var/lib/app app
WORKDIR /app
# The hashed lock (requirements/lock/synth.txt, compiled from requirements/synth.txt).
COPY requirements/lock/synth.txt requirements/lock/
RUN pip install --no-cache-dir --require-hashes -r requirements/lock/synth.txt
COPY shared/ shared/
COPY services/__init__.py services/
COPY services/common/ services/common/
COPY services/synth/ services/synth/
COPY data/sample/ /data/sample/
# The output root belongs to the service user (a named volume takes this ownership when first mounted).
RUN mkdir -p /shards && chown app:app /shards
USER app
EXPOSE 8001
HEALTHCHECK --interval=10s --timeout=3s --retries=5 \
  CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8001/healthz', timeout=2)"]
CMD ["uvicorn", "services.synth.api:app", "--host", "0.0.0.0", "--port", "8001"]
