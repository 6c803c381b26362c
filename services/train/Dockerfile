# train: one-shot fit / eval / export. torch is the pinned CPU build.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
RUN useradd --system --uid 10001 --create-home --home-dir /var/lib/app app
WORKDIR /app
COPY requirements/core.txt requirements/train.txt requirements/
RUN pip install --no-cache-dir --extra-index-url "$TORCH_INDEX_URL" -r requirements/train.txt
COPY shared/ shared/
COPY services/__init__.py services/
COPY services/common/ services/common/
COPY services/train/ services/train/
# The model folder belongs to the service user (a named volume takes this ownership when first mounted).
RUN mkdir -p /models && chown app:app /models
USER app
# A one-shot job: healthy while the process runs.
HEALTHCHECK --interval=30s --timeout=3s CMD ["python", "-c", "import services.train"]
ENTRYPOINT ["python", "-m", "services.train"]
CMD ["--help"]
