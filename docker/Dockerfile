# MVSA images, all FROM scratch (no image registry is reachable): the build context is made by
# docker/build.sh, holding the binaries and exactly the shared libraries `ldd` lists for them.
#
#   rootfs/  glibc, libgcc_s, libstdc++ and the dynamic loader at the paths ldd names
#   bin/     mvsa, edge-agent, fusion-server, zenohd
#   ort/     libonnxruntime.so.1.31.1 (from the PyPI wheel, scripts/setup-ort.sh)
#   models/  the trained model directories, one per domain
#
# Every image carries `mvsa`, whose `mvsa health` subcommand is the healthcheck (there is no shell).

FROM scratch AS base
COPY rootfs/ /
COPY bin/mvsa /usr/local/bin/mvsa
ENV PATH=/usr/local/bin
WORKDIR /tmp

# zenohd has no signal handler: run it under an init (`docker run --init`, compose `init: true`).
FROM base AS router
COPY bin/zenohd /usr/local/bin/zenohd
EXPOSE 7447
ENTRYPOINT ["/usr/local/bin/zenohd"]
CMD ["-l", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]

FROM base AS edge-agent
COPY bin/edge-agent /usr/local/bin/edge-agent
ENTRYPOINT ["/usr/local/bin/edge-agent"]
CMD ["--help"]

FROM base AS fusion-server
COPY ort/ /usr/local/lib/onnxruntime/
COPY models/ /models/
COPY bin/fusion-server /usr/local/bin/fusion-server
ENV ORT_DYLIB_PATH=/usr/local/lib/onnxruntime/libonnxruntime.so.1.31.1
VOLUME ["/data"]
WORKDIR /data
ENTRYPOINT ["/usr/local/bin/fusion-server"]
CMD ["--domain", "onion_sorting", "--models", "/models/onion_sorting", "--data-dir", "/data"]
