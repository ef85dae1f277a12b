# The image docker-compose.yml runs: the same bootstrap as `make run` on a fresh machine.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends make && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY . .
RUN bash scripts/bootstrap.sh
EXPOSE 8000 8080
