# Two stages: build the release binary, then run it on a slim Debian with no toolchain.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src ./src
COPY benches ./benches
COPY proto ./proto
RUN cargo build --release --locked --bin htsched

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 htsched && mkdir -p /var/lib/htsched && chown htsched /var/lib/htsched
COPY --from=build /src/target/release/htsched /usr/local/bin/htsched
USER htsched
# Inside a container the service must listen on every interface to be reachable.
ENV HTSCHED_BIND=0.0.0.0:8080 \
    HTSCHED_DATA_DIR=/var/lib/htsched
EXPOSE 8080
HEALTHCHECK --interval=10s --timeout=2s CMD ["/usr/local/bin/htsched", "--version"]
ENTRYPOINT ["/usr/local/bin/htsched"]
CMD ["serve"]
