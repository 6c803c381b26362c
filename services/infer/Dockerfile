# infer: FastAPI over onnxruntime. No torch, no scikit-learn.
# The base image is a tag: pin it by digest (python:3.11-slim@sha256:...) where the registry can be asked.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
RUN useradd --system --uid 10001 --create-home --home-dir /var/lib/app app
WORKDIR /app
# The hashed lock (requirements/lock/infer.txt, compiled from requirements/infer.txt).
COPY requirements/lock/infer.txt requirements/lock/
RUN pip install --no-cache-dir --require-hashes -r requirements/lock/infer.txt
COPY shared/ shared/
COPY services/__init__.py services/
COPY services/common/ services/common/
COPY services/infer/ services/infer/
# The served graph and its card; not weights.pt (torch weights, for fine-tuning only).
COPY models/default/model.onnx models/default/model.json models/default/
USER app
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --retries=5 \
  CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2)"]
CMD ["python", "-m", "services.infer", "--host", "0.0.0.0", "--port", "8000", "--no-access-log"]
