#!/usr/bin/env bash
# `make image-test`: build the container image with podman for real, run it, call
# /readyz and /predict on it, stop it. Needs root and Debian's podman (installed here
# when missing); not part of `make test`. What it relies on, and why:
#   - podman + runc with cgroupfs and file events (crun and the default ulimits fail in
#     this kind of sandbox): written to /etc/containers/containers.conf when absent;
#   - no registry is reachable, so the base image is Debian bookworm made by debootstrap
#     (from the mirror apt already uses, with python3) and imported with `podman import`;
#   - pip in the build cannot reach PyPI, so the wheels are downloaded on the host into
#     build/wheelhouse/ and the Dockerfile installs from there (--no-index);
#   - the default model (model/artifacts/pedestrians.pt) is baked in when it exists; when
#     it does not yet, a random-weight test artifact is mounted and named by NHUMAN_MODEL;
#   - `podman run --init`, so the server is PID 2 and gets SIGTERM on `podman stop`.
set -euo pipefail
cd "$(dirname "$0")/.."

IMAGE=${IMAGE:-localhost/nhuman:test}
BASE=${BASE:-localhost/nhuman-base:bookworm}
PORT=${PORT:-18000}
PY=${PY:-.venv/bin/python}
NAME=nhuman-image-test-$$
started=$(date +%s)
say() { printf '[image-test %4ss] %s\n' "$(($(date +%s) - started))" "$*"; }

if ! command -v podman >/dev/null || ! command -v runc >/dev/null || ! command -v debootstrap >/dev/null; then
  say "installing podman, buildah, runc, debootstrap (apt)"
  apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q podman buildah runc debootstrap
fi
if [ ! -f /etc/containers/containers.conf ]; then
  say "writing /etc/containers/containers.conf"
  mkdir -p /etc/containers
  cat >/etc/containers/containers.conf <<'CONF'
[containers]
default_ulimits = ["nofile=20000:20000", "nproc=32768:32768"]

[engine]
runtime = "runc"
cgroup_manager = "cgroupfs"
events_logger = "file"
CONF
fi

if ! podman image exists "$BASE"; then
  mirror=$( (cat /etc/apt/sources.list /etc/apt/sources.list.d/* 2>/dev/null || true) \
    | awk '/^(URIs:|deb) +https?:\/\/[^ ]*debian/ && !/security/ {print $2; exit}')
  say "debootstrap bookworm (minbase + python3) from ${mirror:?no Debian mirror in apt sources}"
  root=$(mktemp -d)
  debootstrap --variant=minbase --include=python3,python3-venv,passwd,ca-certificates bookworm "$root" "$mirror" >/dev/null
  tar -C "$root" -c . | podman import --change 'CMD ["/bin/bash"]' - "$BASE" >/dev/null
  rm -rf "$root"
fi

say "downloading wheels into build/wheelhouse (the build has no route to PyPI)"
mkdir -p build/wheelhouse
# shellcheck disable=SC2046
"$PY" -m pip download --quiet -d build/wheelhouse -c constraints.txt setuptools wheel \
  $("$PY" -c 'import tomllib; print(" ".join(d for f in ("pyproject.toml", "clients/pyproject.toml") for d in tomllib.load(open(f, "rb"))["project"]["dependencies"]))')

say "podman build (base $BASE)"
build_started=$(date +%s)
podman build --quiet --format docker --build-arg "BASE_IMAGE=$BASE" -t "$IMAGE" . >/dev/null
say "built $IMAGE in $(($(date +%s) - build_started)) s; size $(podman image inspect "$IMAGE" --format '{{.Size}}' | awk '{printf "%.0f MB", $1/1e6}')"

run_args=(--rm -d --init --name "$NAME" -p "127.0.0.1:$PORT:8000")
if [ ! -f model/artifacts/pedestrians.pt ]; then
  models=$(mktemp -d)
  "$PY" -c "import sys; from service.testing import export_test_model; export_test_model(sys.argv[1])" "$models/test.pt"
  chmod -R a+rX "$models"
  run_args+=(-v "$models:/models:ro" -e NHUMAN_MODEL=/models/test.pt)
  say "no model/artifacts/pedestrians.pt yet: running with a random-weight test artifact"
fi
cleanup() { podman stop -t 15 "$NAME" >/dev/null 2>&1 || true; }
trap cleanup EXIT
podman run "${run_args[@]}" "$IMAGE" >/dev/null
say "started container $NAME on 127.0.0.1:$PORT"

for _ in $(seq 120); do
  if curl -fsS "http://127.0.0.1:$PORT/readyz" >/dev/null 2>&1; then break; fi
  sleep 1
done
say "/readyz: $(curl -sS "http://127.0.0.1:$PORT/readyz")"
curl -fsS "http://127.0.0.1:$PORT/readyz" >/dev/null
answer=$(curl -fsS -X POST "http://127.0.0.1:$PORT/predict" -H 'content-type: application/json' \
  -d @examples/pedestrians.json)
echo "$answer" | "$PY" -c '
import json, sys
body = json.load(sys.stdin)
preds, model = body["predictions"], body["model"]
samples = preds[0]["samples"]
name, version, ms = model["name"], model["version"], body["timing"]["total_ms"]
print(f"/predict: model {name} {version}, {len(preds)} predictions of {len(samples)}x{len(samples[0])}x2, {ms:.1f} ms")
'
# No systemd here, so podman cannot schedule the image's HEALTHCHECK (it says so on run);
# run it once by hand instead: the same command a Docker engine would run.
podman healthcheck run "$NAME" >/dev/null
say "HEALTHCHECK (GET /healthz from inside the container): healthy"
stop_started=$(date +%s)
podman stop -t 15 "$NAME" >/dev/null
trap - EXIT
say "stopped in $(($(date +%s) - stop_started)) s (SIGTERM, graceful); image-test passed"
