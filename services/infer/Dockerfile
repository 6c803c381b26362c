# infer: FastAPI over onnxruntime. No torch, no scikit-learn.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
WORKDIR /app
COPY requirements/core.txt requirements/infer.txt requirements/
RUN pip install --no-cache-dir -r requirements/infer.txt
COPY shared/ shared/
COPY services/__init__.py services/
COPY services/common/ services/common/
COPY services/infer/ services/infer/
# The served graph and its card; not weights.pt (torch weights, for fine-tuning only).
COPY models/default/model.onnx models/default/model.json models/default/
EXPOSE 8000
CMD ["python", "-m", "services.infer", "--host", "0.0.0.0", "--port", "8000", "--no-access-log"]
