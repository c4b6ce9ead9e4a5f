# huntswarm: one image for every role (router, world, agent, recorder); `hunt` is the entrypoint.
#
#   With a registry and internet:  docker build -t huntswarm:latest .
#   Without (no registry, no PyPI in the build):  docker/build-offline.sh
#     (imports a debootstrapped Debian bookworm + python3 as huntswarm-base:bookworm if that tag
#     is missing, puts the host's wheels into build/wheels/, which this file then uses, and
#     builds with --build-arg BASE_IMAGE=huntswarm-base:bookworm).
#
# Works with both bases: the official image's python is /usr/local/bin/python3, Debian's is
# /usr/bin/python3; both are `python3` on PATH and both have venv (Debian's python3 refuses pip
# installs into the system, PEP 668, so everything goes into /opt/venv).
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1
RUN python3 -m venv /opt/venv
# Dependencies first (their layer survives source edits), then the project itself.
# build/wheels/ in the context with wheels in it -> offline install from them (--no-index);
# no wheels (the glob matches nothing) -> PyPI as usual.
COPY pyproject.toml build/wheel[s] /wheels/
RUN set -eu; \
    if ls /wheels/*.whl >/dev/null 2>&1; then \
        echo "installing from the wheels of build/wheels (no index)"; \
        echo "--no-index --find-links /wheels" >/wheels/pip-args; \
    else : >/wheels/pip-args; fi; \
    python3 -c 'import tomllib; print("\n".join(tomllib.load(open("/wheels/pyproject.toml", "rb"))["project"]["dependencies"]))' \
        >/wheels/requirements.txt; \
    /opt/venv/bin/pip install -q $(cat /wheels/pip-args) -r /wheels/requirements.txt
# only what the package is made of: edits to docker/, tests/ or docs/ keep this layer and the
# kernels' compile below
COPY pyproject.toml README.md /src/
COPY agent /src/agent
COPY world /src/world
COPY tools /src/tools
RUN /opt/venv/bin/pip install -q $(cat /wheels/pip-args) --no-deps /src \
    && /opt/venv/bin/hunt --help >/dev/null
# compile the estimator's kernels into numba's cache now (seconds each, else in every robot
# container on its first start); the directory stays writable for the hunt user, since numba
# only uses a cache directory it can write to
RUN mkdir -p /opt/numba-cache \
    && NUMBA_CACHE_DIR=/opt/numba-cache /opt/venv/bin/python -c \
        'from agent import kernels; assert kernels.available(), kernels.why_not(); kernels.warm();'\
'from world import physics; physics.prepare_kernel(); assert not physics.kernel_why_not()'

FROM ${BASE_IMAGE}
COPY --from=build /opt/venv /opt/venv
COPY --from=build /opt/numba-cache /opt/numba-cache
COPY docker/entrypoint.sh docker/probe.py docker/init.py /opt/hunt-docker/
RUN set -eu; \
    command -v setpriv >/dev/null || { echo "the base image has no setpriv (util-linux)" >&2; exit 1; }; \
    chmod 0755 /opt/hunt-docker/entrypoint.sh; \
    (getent group hunt >/dev/null || groupadd --gid 1000 hunt); \
    (getent passwd hunt >/dev/null || useradd --uid 1000 --gid 1000 --create-home --shell /bin/sh hunt); \
    mkdir -p /runs /scenarios && chown hunt:hunt /runs; \
    chown -R hunt:hunt /opt/numba-cache
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 HOME=/home/hunt \
    NUMBA_CACHE_DIR=/opt/numba-cache
USER hunt
WORKDIR /home/hunt
EXPOSE 7447
ENTRYPOINT ["hunt"]
CMD ["--help"]
