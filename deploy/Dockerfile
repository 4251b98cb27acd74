# syntax=docker/dockerfile:1
# The reward-server image: built with cargo, run with the ONNX Runtime library from its PyPI wheel.
#
# Build from the repository root (the build context is the repository; see Dockerfile.dockerignore):
#   docker build -f deploy/Dockerfile -t reward-server .
#   docker build -f deploy/Dockerfile --build-arg MODEL=models/clip-vit-b32 -t reward-server:vit-b32 .
# Run with the baked-in model, or mount another model directory over /models/model:
#   docker run --rm -p 50051:50051 -p 9464:9464 reward-server
#   docker run --rm -p 50051:50051 -p 9464:9464 -v "$PWD/models/clip-vit-b32:/models/model:ro" reward-server
# Flags are environment variables (REWARD_THREADS, REWARD_MAX_BATCH, ...; see `reward-server --help`)
# or arguments after the image name.
#
# The OpenVINO flavour is the same Dockerfile with the onnxruntime-openvino wheel's library and
# OpenVINO beside it (215 MB of libraries, the CPU wheel's 29 MB; x86-64 only; OpenVINO's CPU
# device: its GPU plugin needs an OpenCL ICD the image lacks).
# The wheel's newest release is 1.24.1 (the Makefile's OPENVINO_VERSION; a test checks), so both
# build args change together:
#   docker build -f deploy/Dockerfile --build-arg ORT_PACKAGE=onnxruntime-openvino --build-arg ORT_VERSION=1.24.1 -t reward-server:0.1.0-openvino .
# The device is picked at run time, not baked in: the server's default, --device auto, looks at the
# library and the CPU. This image's library has OpenVINO, so it serves on OpenVINO's CPU device, in
# bf16 where the CPU has it in hardware (AMX or AVX-512 BF16), else in fp32, after checking its
# output against the CPU provider at start (below --min-fidelity it serves on the CPU provider, with
# a warning). The default image's library has only the CPU provider, so auto serves there:
#   docker run --rm -p 50051:50051 -p 9464:9464 reward-server:0.1.0-openvino
# An explicit REWARD_DEVICE (e.g. -e REWARD_DEVICE=openvino -e REWARD_OPENVINO_PRECISION=bf16, which
# stops start-up rather than fall back) or REWARD_OPENVINO_PRECISION always wins over auto.

ARG RUST_VERSION=1.92
ARG PYTHON_VERSION=3.11
ARG DEBIAN_VERSION=bookworm
# The wheel the ONNX Runtime library comes from: onnxruntime (the CPU provider) or
# onnxruntime-openvino (with ORT_VERSION=1.24.1, see above).
ARG ORT_PACKAGE=onnxruntime
# Keep in step with ORT_VERSION in the Makefile (a test checks).
ARG ORT_VERSION=1.31.1

FROM rust:${RUST_VERSION}-slim-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto proto
COPY src src
COPY benches benches
# Files the source embeds at compile time (include_str!/include_bytes!).
COPY data data
# The workspace's other member: cargo loads its manifest (which needs its targets' files), but
# only the server crate is built.
COPY crates crates
RUN cargo build --release --locked -p reward-server --bin reward-server \
    && install -D target/release/reward-server /out/reward-server

# Only the shared libraries of the wheel are needed, not its Python package: every lib*.so* of its
# capi folder, which find each other there (RPATH $ORIGIN). The CPU wheel's are libonnxruntime and
# libonnxruntime_providers_shared; the OpenVINO wheel's add the OpenVINO provider, OpenVINO, its
# device plugins (loaded at run time from that folder) and TBB. `test -f` stops the build when the
# wheel has no libonnxruntime.so.${ORT_VERSION}, which ORT_DYLIB_PATH below names.
FROM python:${PYTHON_VERSION}-slim-bookworm AS onnxruntime
ARG ORT_PACKAGE
ARG ORT_VERSION
RUN pip install --no-cache-dir --no-deps --target /wheel "${ORT_PACKAGE}==${ORT_VERSION}" \
    && test -f "/wheel/onnxruntime/capi/libonnxruntime.so.${ORT_VERSION}" \
    && mkdir -p /out \
    && cp /wheel/onnxruntime/capi/lib*.so* /out/

# The runtime needs no Python: the health check is the server binary's own `health` subcommand.
FROM debian:${DEBIAN_VERSION}-slim
ARG ORT_VERSION
# The model baked in: snake-clip, trained on the Snake world (random-weight tiny-clip is for tests
# only). Build with MODEL=models/clip-vit-b32 (see the README) for real robot frames.
ARG MODEL=models/snake-clip
RUN useradd --system --uid 10001 --user-group --no-create-home --home-dir /nonexistent \
        --shell /usr/sbin/nologin reward
COPY --from=onnxruntime /out/ /opt/onnxruntime/lib/
COPY --from=build /out/reward-server /usr/local/bin/reward-server
COPY ${MODEL} /models/model
ENV ORT_DYLIB_PATH=/opt/onnxruntime/lib/libonnxruntime.so.${ORT_VERSION} \
    REWARD_MODEL=/models/model \
    REWARD_MODEL_HEADS=true \
    REWARD_LISTEN=0.0.0.0:50051 \
    REWARD_METRICS_LISTEN=0.0.0.0:9464 \
    RUST_LOG=info
USER 10001:10001
EXPOSE 50051 9464
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD ["reward-server", "health", "--server", "127.0.0.1:50051", "--timeout", "2s"]
ENTRYPOINT ["reward-server"]
