# The GVX stack: a brick store and a CPU render node on a private network; only the render
# node's port is published, on the host's 127.0.0.1. Read by podman-compose 1.0.3 and Compose v2.
#   GVX_STORES   folder of .gvx stores, mounted read-only at /stores   (default ./stores)
#   GVX_SECRETS  folder with tls.crt, tls.key (certificate valid for the names brickstore,
#                render, localhost, 127.0.0.1), ca.crt (what signed it) and token (bearer token,
#                16+ characters), mounted read-only at /secrets      (default ./secrets)
#   GVX_RENDER_PORT  host port (127.0.0.1 only) of the render node  (default 50052)
#   GVX_IMAGE_TAG    tag of the gvx-brickstore and gvx-render images, as built by
#                    build_images.sh with the same variable                 (default latest)
# Both services listen on 0.0.0.0 inside the network, so both use TLS + the bearer token.
# No top-level version: the Compose Specification made it obsolete (Compose v2 warns about it).

services:
  brickstore:
    image: localhost/gvx-brickstore:${GVX_IMAGE_TAG:-latest}
    command: ["--root", "/stores", "--listen", "0.0.0.0:50051",
              "--tls-cert", "/secrets/tls.crt", "--tls-key", "/secrets/tls.key",
              "--token-file", "/secrets/token", "--require-auth"]
    volumes:
      - ${GVX_STORES:-./stores}:/stores:ro
      - ${GVX_SECRETS:-./secrets}:/secrets:ro
    networks: [gvx]
    read_only: true
    cap_drop: [ALL]
    security_opt: ["no-new-privileges"]
    restart: "no"

  render:
    image: localhost/gvx-render:${GVX_IMAGE_TAG:-latest}
    command: ["--brickstore", "brickstore:50051", "--device", "cpu",
              "--listen", "0.0.0.0:50052",
              "--brickstore-ca", "/secrets/ca.crt", "--brickstore-token-file", "/secrets/token",
              "--tls-cert", "/secrets/tls.crt", "--tls-key", "/secrets/tls.key",
              "--token-file", "/secrets/token", "--require-auth"]
    depends_on: [brickstore]
    volumes:
      - ${GVX_SECRETS:-./secrets}:/secrets:ro
    ports:
      - "127.0.0.1:${GVX_RENDER_PORT:-50052}:50052"
    networks: [gvx]
    read_only: true
    cap_drop: [ALL]
    security_opt: ["no-new-privileges"]
    restart: "no"

networks:
  gvx:
    driver: bridge
