# jouleplan HTTP service.
#
#   docker build -t jouleplan .
#   docker run -p 8080:8080 -v jouleplan-data:/data jouleplan
#
# The build needs only crates.io (SQLite and Swagger UI are compiled in); the runtime image
# needs no network at all.

# ---- build -----------------------------------------------------------------------------
FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
# No debug information in the image's binary (the release profile keeps it for profiling):
# 16 MB instead of 78 MB.
ENV CARGO_PROFILE_RELEASE_DEBUG=false \
    CARGO_PROFILE_RELEASE_STRIP=symbols

# Dependencies first, so editing the crate does not rebuild them: a stub crate with the real
# manifest and lock file (every target the manifest declares needs a file, or cargo refuses
# to read it).
COPY Cargo.toml Cargo.lock ./
RUN mkdir -p src benches \
    && echo 'fn main() {}' > src/main.rs \
    && touch src/lib.rs \
    && for b in dynamics identify planner; do echo 'fn main() {}' > "benches/$b.rs"; done \
    && cargo build --release --locked --bin jouleplan \
    && rm -rf src benches

COPY src ./src
COPY benches ./benches
COPY fixtures ./fixtures
COPY openapi ./openapi
# Touch the sources so cargo rebuilds the crate over the stub.
RUN touch src/main.rs src/lib.rs \
    && cargo build --release --locked --bin jouleplan \
    && install -D target/release/jouleplan /out/jouleplan

# ---- runtime ---------------------------------------------------------------------------
FROM debian:bookworm-slim AS runtime

RUN groupadd --system --gid 10001 jouleplan \
    && useradd --system --uid 10001 --gid jouleplan --home-dir /data --shell /usr/sbin/nologin jouleplan \
    && mkdir -p /data \
    && chown jouleplan:jouleplan /data

COPY --from=build /out/jouleplan /usr/local/bin/jouleplan

ENV JOULEPLAN_ADDR=0.0.0.0:8080 \
    JOULEPLAN_DB=/data/jouleplan.sqlite3 \
    JOULEPLAN_LOG_FORMAT=json \
    RUST_LOG=info

USER jouleplan:jouleplan
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8080

# The binary checks itself (no curl in the image); an unspecified address means localhost.
HEALTHCHECK --interval=30s --timeout=5s --start-period=10s --retries=3 \
    CMD ["/usr/local/bin/jouleplan", "healthcheck", "--timeout", "3"]

# SIGTERM (docker stop) lets in-flight requests finish.
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/jouleplan"]
CMD ["serve"]
