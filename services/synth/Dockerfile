# synth-api and synth-worker: the job API and the RQ workers (no torch).
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
WORKDIR /app
COPY requirements/core.txt requirements/synth.txt requirements/
RUN pip install --no-cache-dir -r requirements/synth.txt
COPY shared/ shared/
COPY services/__init__.py services/
COPY services/common/ services/common/
COPY services/synth/ services/synth/
COPY data/sample/ /data/sample/
EXPOSE 8001
CMD ["uvicorn", "services.synth.api:app", "--host", "0.0.0.0", "--port", "8001"]
