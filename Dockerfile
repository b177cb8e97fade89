# Two stages: build the release binary, then run it on a slim Debian with no toolchain.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src ./src
COPY benches ./benches
COPY proto ./proto
RUN cargo build --release --locked --bin htsched

FROM debian:bookworm-slim
# curl is only for the HEALTHCHECK below (bookworm-slim has no HTTP client).
RUN apt-get update \
 && apt-get install -y --no-install-recommends curl \
 && rm -rf /var/lib/apt/lists/*
RUN useradd --system --uid 10001 htsched && mkdir -p /var/lib/htsched && chown htsched /var/lib/htsched
COPY --from=build /src/target/release/htsched /usr/local/bin/htsched
USER htsched
# Inside a container the service must listen on every interface to be reachable.
ENV HTSCHED_BIND=0.0.0.0:8080 \
    HTSCHED_DATA_DIR=/var/lib/htsched
EXPOSE 8080
# Probe the running server: GET /healthz on the port of HTSCHED_BIND (the environment overrides
# the config file's `bind`, so this is the port the server listens on unless `--bind` is given).
HEALTHCHECK --interval=10s --timeout=3s --start-period=5s --retries=3 \
    CMD ["/bin/sh", "-c", "curl -fsS --max-time 2 -o /dev/null \"http://127.0.0.1:${HTSCHED_BIND##*:}/healthz\" || exit 1"]
ENTRYPOINT ["/usr/local/bin/htsched"]
CMD ["serve"]
