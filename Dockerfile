# One image for the server and the rollout workers: the project with its server extra.
# Build from the repository root: docker build -t mboa .
FROM python:3.11-slim

# The optimizer's matrices are small; a second BLAS thread only makes asks slower (docs/results/).
ENV OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONUNBUFFERED=1

WORKDIR /src
COPY pyproject.toml README.md LICENSE ./
COPY mboa ./mboa
COPY client ./client
COPY service ./service
COPY sims ./sims
COPY bench ./bench
RUN pip install --no-cache-dir '.[server]' && rm -rf /src

# /data: the store; ~/.local/state: the workers' spools of unacknowledged tells (volumes in compose).
RUN useradd --create-home --uid 10001 mboa && mkdir /data && chown mboa /data \
    && mkdir -p /home/mboa/.local/state && chown -R mboa /home/mboa/.local
USER mboa
WORKDIR /home/mboa
# The compiled rollout kernel of the model rollouts, built once here instead of in the first MBOA ask.
ENV NUMBA_CACHE_DIR=/home/mboa/.cache/numba
RUN python -c "from mboa.service.optimizer.compiled import warm_up; warm_up()"
EXPOSE 8080
ENTRYPOINT ["mboa"]
# Serving 0.0.0.0 needs a token file (MBOA_TOKEN_FILE, or --token-file), or an explicit --insecure-no-auth.
CMD ["serve", "--storage", "sqlite:////data/mboa.db", "--http", "0.0.0.0:8080"]
