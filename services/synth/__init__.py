"""The synthesis job service: FastAPI job API, RQ chunk jobs and the worker."""
