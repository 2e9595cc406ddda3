# One image for the API and the workers: `casrl serve` or `casrl worker`.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    OMP_NUM_THREADS=1

WORKDIR /app
COPY pyproject.toml README.md ./
COPY casrl ./casrl
COPY service ./service
COPY workers ./workers
COPY examples ./examples
RUN pip install ".[s3]"

RUN useradd --create-home casrl
USER casrl
EXPOSE 8000
ENTRYPOINT ["casrl"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000"]
