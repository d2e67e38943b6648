# syntax=docker/dockerfile:1
# handmodel gRPC service. Build:  docker build -t handmodel .
# Run:    docker run --rm -p 50051:50051 -v handmodel-data:/data handmodel
# The SQLite database lives in the /data volume; the server listens on 0.0.0.0:50051 and logs to
# stderr. Configuration is by the HANDMODEL_* environment variables (`handmodel serve --help`).
# PostgreSQL instead (several replicas): HANDMODEL_DATABASE=postgres://..., HANDMODEL_DATABASE_OWNER
# and HANDMODEL_KEY_FILE (e.g. in the /keys volume); compose.yaml and docs/postgres.md.

# ---- build: the release binary (proto compiled by the pure-Rust protox, SQLite bundled) ----
FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto ./proto
# Both backends' migrations (migrations/sqlite/, migrations/postgres/), embedded in the binary.
COPY migrations ./migrations
COPY benches ./benches
COPY src ./src
# The workspace names tools/ (the load generators) as a member; only the service is built.
COPY tools ./tools
# The cache mounts keep the crate registry and the target directory between builds; the binary
# is copied out of the mounted target directory within the same step.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p handmodel --bin handmodel \
    && install -D -m 0755 target/release/handmodel /out/handmodel

# ---- runtime: glibc and libgcc only, both in debian:bookworm-slim ----
FROM debian:bookworm-slim AS runtime
LABEL org.opencontainers.image.title="handmodel" \
      org.opencontainers.image.description="Personalised kinematic hand models for rehabilitation clinics (gRPC)" \
      org.opencontainers.image.licenses="MIT OR Apache-2.0"
RUN groupadd --system --gid 10001 handmodel \
    && useradd --system --uid 10001 --gid handmodel --home-dir /data --no-create-home \
       --shell /usr/sbin/nologin handmodel \
    && mkdir -p /data /keys \
    && chown handmodel:handmodel /data /keys
COPY --from=build /out/handmodel /usr/local/bin/handmodel
# NO_COLOR: plain log lines (no ANSI colours) for docker logs and log collectors.
ENV HANDMODEL_DATABASE=/data/handmodel.db \
    HANDMODEL_LISTEN=0.0.0.0:50051 \
    NO_COLOR=1
VOLUME /data
WORKDIR /data
USER 10001:10001
EXPOSE 50051
# `handmodel health` asks grpc.health.v1 at HANDMODEL_LISTEN (0.0.0.0 is asked on loopback) and
# exits 0 only when the server is SERVING.
HEALTHCHECK --interval=30s --timeout=5s --start-period=10s --retries=3 \
    CMD ["handmodel", "health", "--timeout-s", "3"]
# SIGTERM (docker stop) lets in-flight calls finish, up to HANDMODEL_SHUTDOWN_GRACE_S (default
# 10 s, docker stop's own default); the binary handles it itself as PID 1.
ENTRYPOINT ["handmodel"]
CMD ["serve"]
