# roimesh service image: `docker build -t roimesh .` then
# `docker run -p 8080:8080 -v roimesh-data:/data roimesh`.

# ---- build: the release binary, dependencies cached in their own layer
FROM rust:1-bookworm AS builder
WORKDIR /src
# Dependencies first, against an empty crate, so that editing the sources
# does not rebuild them.
COPY Cargo.toml Cargo.lock ./
RUN sed -i '/^\[\[bench\]\]/,/^$/d' Cargo.toml \
 && mkdir -p src && echo 'fn main() {}' > src/main.rs && touch src/lib.rs \
 && cargo build --release --locked --bin roimesh \
 && rm -rf src
COPY Cargo.toml Cargo.lock ./
COPY src ./src
COPY api ./api
# The benches named in Cargo.toml are not part of the image.
RUN sed -i '/^\[\[bench\]\]/,/^$/d' Cargo.toml \
 && touch src/main.rs src/lib.rs \
 && cargo build --release --locked --bin roimesh \
 && strip target/release/roimesh

# ---- runtime: Debian slim, no compiler, no shell tools needed
FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 roimesh \
 && useradd --system --uid 10001 --gid roimesh --home-dir /data --shell /usr/sbin/nologin roimesh \
 && mkdir -p /data && chown roimesh:roimesh /data
COPY --from=builder /src/target/release/roimesh /usr/local/bin/roimesh
COPY --from=builder /src/api/openapi.yaml /usr/share/roimesh/openapi.yaml

ENV ROIMESH_BIND=0.0.0.0:8080 \
    ROIMESH_DATA_DIR=/data \
    ROIMESH_LOG=info \
    ROIMESH_LOG_FORMAT=json
USER roimesh:roimesh
VOLUME ["/data"]
EXPOSE 8080
# The binary checks itself (GET /healthz on ROIMESH_BIND): no curl in the image.
HEALTHCHECK --interval=30s --timeout=5s --start-period=10s --retries=3 \
  CMD ["/usr/local/bin/roimesh", "healthcheck"]
# SIGTERM stops gracefully: running jobs go back to the queue for the next start.
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/roimesh"]
CMD ["serve"]
