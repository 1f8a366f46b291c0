# One image for every swarmshare process: keygen, router, server, agent, vehicle-sim.
# Build from the repository root:  docker build -f deploy/Dockerfile -t swarmshare:0.1.0 .
# Run:                             docker run --rm swarmshare:0.1.0 server --id 3 --config ...
#
# BASE is any Debian-family image with Python >= 3.11 and its venv module: the official Python
# image by default; `make compose-test` builds from a Debian bookworm root filesystem made with
# debootstrap (python3, python3-venv), where no registry is reachable.
ARG BASE=python:3.11-slim
FROM ${BASE}

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/swarmshare/bin:$PATH

# The project lives in its own virtual environment, whatever Python packages the base has.
# Dependencies first (the base ones and the px4 extra, for agents flying PX4 and the
# emulator), so that a code change does not reinstall numpy, scipy and zenoh.
WORKDIR /src
COPY pyproject.toml README.md ./
RUN python3 -m venv /opt/swarmshare \
 && python3 -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; print('\n'.join(p['dependencies'] + p['optional-dependencies']['px4']))" > /tmp/requirements.txt \
 && pip install --quiet -r /tmp/requirements.txt \
 && rm /tmp/requirements.txt
COPY protocol protocol
COPY services services
COPY scenarios scenarios
RUN pip install --quiet --no-deps '.[px4]' && rm -rf /src

# An unprivileged user owns the key and result folders; named volumes mounted there start out
# with this ownership, and key files must belong to the user who reads them (mode 0600).
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/swarmshare swarmshare \
 && install -d -o swarmshare -g swarmshare -m 0755 /var/lib/swarmshare /var/lib/swarmshare/results \
 && install -d -o swarmshare -g swarmshare -m 0700 /var/lib/swarmshare/keys
USER swarmshare
WORKDIR /var/lib/swarmshare

ENTRYPOINT ["swarmshare"]
CMD ["--help"]
