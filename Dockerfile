# fzascan service image. Untested here: the development machines have no container engine.
FROM python:3.11-slim-bookworm
RUN apt-get update \
 && apt-get install -y --no-install-recommends libzbar0 gir1.2-aravis-0.8 libgirepository1.0-dev \
        libcairo2-dev pkg-config gcc \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/fzascan
COPY pyproject.toml README.md ./
COPY pipeline pipeline
COPY drivers drivers
COPY service service
COPY bench bench
COPY cli cli
RUN pip install --no-cache-dir '.[aravis]' \
 && apt-get purge -y gcc && apt-get autoremove -y
RUN useradd --system --gid video fzascan && mkdir /data && chown fzascan /data
USER fzascan
ENV FZASCAN_JOURNAL_PATH=/data/journal.sqlite3 NUMBA_CACHE_DIR=/data/numba-cache
EXPOSE 8000
# binding 0.0.0.0 inside the container requires FZASCAN_TOKEN (see deploy/fzascan.env)
CMD ["fzascan", "serve", "--no-web"]
