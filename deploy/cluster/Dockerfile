# The one crowdnav image the Kubernetes manifests run (router, learner and actors alike).
#   docker build -f deploy/cluster/Dockerfile -t registry.example.com/crowdnav:latest .
#   docker build -f deploy/cluster/Dockerfile --build-arg FEATURES=tls -t ... .   # TLS links
FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
ARG FEATURES=""
RUN cargo build --release --locked --bin crowdnav ${FEATURES:+--features "$FEATURES"}

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 crowdnav
COPY --from=build /src/target/release/crowdnav /usr/local/bin/crowdnav
USER 10001
ENTRYPOINT ["crowdnav"]
