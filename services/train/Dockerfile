# train: one-shot fit / eval / export. torch is the pinned CPU build.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
WORKDIR /app
COPY requirements/core.txt requirements/train.txt requirements/
RUN pip install --no-cache-dir --extra-index-url "$TORCH_INDEX_URL" -r requirements/train.txt
COPY shared/ shared/
COPY services/__init__.py services/
COPY services/common/ services/common/
COPY services/train/ services/train/
ENTRYPOINT ["python", "-m", "services.train"]
CMD ["--help"]
