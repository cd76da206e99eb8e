# hint-server with the shipped models, on a slim Debian base. Build from the repository root:
#   docker build -f deploy/Dockerfile -t hint-server .
# Run (certificates and credentials mounted, never baked into the image):
#   docker run -p 50051:50051 -p 50052:50052 -v $PWD/secrets:/etc/hint:ro hint-server
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
# Only the server: no burn, no Parquet (see README); about 9 minutes on 2 cores.
RUN cargo build --release --locked -p hint-server \
 && cp target/release/hint-server /hint-server

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 hint
COPY --from=build /hint-server /usr/local/bin/hint-server
COPY assets/models/default /models
USER 10001
EXPOSE 50051 50052 9100
# TLS and tokens from /etc/hint (ca.pem is for clients; the server needs server.pem,
# server-key.pem and tokens.toml). The health port is plaintext and serves health only.
ENTRYPOINT ["hint-server", "--models", "/models", "--listen", "0.0.0.0:50051", \
  "--health-listen", "0.0.0.0:50052", "--metrics", "0.0.0.0:9100", "--device", "cpu", \
  "--tls-cert", "/etc/hint/server.pem", "--tls-key", "/etc/hint/server-key.pem", \
  "--tokens", "/etc/hint/tokens.toml"]
