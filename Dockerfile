# Multi-stage build of the posegnn binaries: the server and the weights, train and eval tools.
# The runtime image's entrypoint and a demo scene come with issue 7.
FROM rust:1-bookworm AS build
WORKDIR /src
# Dependencies first, against a dummy crate, so code edits do not rebuild them.
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto proto
RUN mkdir -p src/bin benches examples \
    && echo 'fn main() {}' > src/bin/posegnn-weights.rs \
    && echo 'fn main() {}' > benches/backbone.rs \
    && echo '' > src/lib.rs \
    && cargo build --release --bins \
    && rm -rf src benches examples
COPY src src
COPY benches benches
COPY examples examples
RUN touch src/lib.rs && cargo build --release --bins

FROM debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates python3-pip \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --create-home --uid 10001 posegnn \
    && mkdir -p /weights /models && chown posegnn /weights /models
COPY --from=build /src/target/release/posegnn-weights /src/target/release/posegnn-train \
    /src/target/release/posegnn-eval /src/target/release/posegnn-server /usr/local/bin/
EXPOSE 50051 9090
USER posegnn
ENV POSEGNN_WEIGHTS_DIR=/weights
ENTRYPOINT ["posegnn-weights"]
CMD ["fetch", "efficientnet-lite0"]
