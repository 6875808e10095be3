#!/usr/bin/env bash
# `make images`: builds prrd's two container images from deploy/Containerfile with buildah, checks
# each inside itself, and prints their sizes.
#   prr/prrd-serve:VERSION  the lean prrd (no libtorch, no MuJoCo) and prrctl: the serving replicas
#   prr/prrd-train:VERSION  the default prrd with libtorch and MuJoCo, and prrctl: the trainer
# No image can be pulled, so the base is a Debian bookworm made here with debootstrap and
# `podman import` (once; kept as localhost/prr-base:bookworm). The builder stage mounts the host's
# Rust toolchain, cargo registry, setup.sh's cache and target folder (`buildah bud --volume`, at
# the same paths), so a warm target folder is reused and none of them lands in an image.
# Needs root (debootstrap, buildah); installs podman, buildah and debootstrap with apt-get where
# missing.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"
cache="${PRR_CACHE:-$HOME/.cache/prr}"
cargo_home="${CARGO_HOME:-$HOME/.cargo}"
rustup_home="${RUSTUP_HOME:-$HOME/.rustup}"
target="${CARGO_TARGET_DIR:-$repo/target}"
case "$target" in /*) ;; *) target="$repo/$target" ;; esac
version="$(sed -n 's/^version = "\(.*\)"/\1/p' Cargo.toml | head -1)"
base=localhost/prr-base:bookworm
serve_image="prr/prrd-serve:$version"
train_image="prr/prrd-train:$version"

missing=()
for tool in podman buildah debootstrap; do command -v "$tool" >/dev/null || missing+=("$tool"); done
if [ "${#missing[@]}" -gt 0 ]; then
  echo "images: installing ${missing[*]} with apt-get"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi
# The builder mounts this cache: fill it on the host first.
bash scripts/setup.sh
mkdir -p "$target"

if ! buildah inspect --type image "$base" >/dev/null 2>&1; then
  echo "images: making $base with debootstrap (minbase)"
  rootfs="$(mktemp -d)"
  trap 'rm -rf "$rootfs"' EXIT
  debootstrap --variant=minbase bookworm "$rootfs" >/dev/null
  tar -C "$rootfs" -c . | podman import - "$base" >/dev/null
  rm -rf "$rootfs"
  trap - EXIT
fi

build=(buildah bud --isolation chroot --layers -f deploy/Containerfile
  --build-arg "BASE=$base" --build-arg "SRC=$repo" --build-arg "PRR_CACHE=$cache"
  --build-arg "CARGO_HOME=$cargo_home" --build-arg "RUSTUP_HOME=$rustup_home"
  --build-arg "CARGO_TARGET_DIR=$target"
  --volume "$cache:$cache" --volume "$cargo_home:$cargo_home" --volume "$rustup_home:$rustup_home"
  --volume "$target:$target"
  --label "org.opencontainers.image.revision=$(git rev-parse HEAD 2>/dev/null || echo unknown)")
"${build[@]}" --target serve -t "$serve_image" .
"${build[@]}" --target train -t "$train_image" .

# Each image checks itself: prrd starts, serves the shipped models on a loopback port (chroot
# isolation shares the host's network) and answers a GetAction that the image's prrctl sends.
port="$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
obs=0.1,0.1,0,1,1,1,1,1,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0
selftest="prrd serve --models /usr/local/share/prr/models --listen 127.0.0.1:$port --metrics-listen off \
  >/tmp/prrd.log 2>&1 & pid=\$!
for i in \$(seq 1 60); do prrctl --addr http://127.0.0.1:$port health >/dev/null 2>&1 && break; sleep 0.5; done
prrctl --addr http://127.0.0.1:$port act --model fetch-the-key --task key1 --greedy --obs $obs; rc=\$?
kill -TERM \$pid; wait \$pid || true
[ \$rc -eq 0 ] || cat /tmp/prrd.log
exit \$rc"
containers=()
trap 'for c in "${containers[@]}"; do buildah rm "$c" >/dev/null; done' EXIT
check() { # image, a further check
  local ctr
  ctr="$(buildah from "$1")"
  containers+=("$ctr")
  echo "images: $1: $(buildah run --isolation chroot "$ctr" -- prrd --version)"
  buildah run --isolation chroot "$ctr" -- sh -c "$selftest"
  buildah run --isolation chroot "$ctr" -- sh -c "$2"
  echo "images: $1: self-test passed"
}
# The serving image is the lean build: nothing of libtorch or MuJoCo in it or linked.
check "$serve_image" "! ldd /usr/local/bin/prrd | grep -E 'libtorch|libc10|libmujoco' && test ! -e /opt/prr/libtorch"
# The trainer's engine: an in-process episode of SwimmerGather on MuJoCo's physics.
check "$train_image" "prrd eval --dir /usr/local/share/prr/models/swimmer-gather/3 --env swimmer-gather --task g22-r0 --episodes 1"
buildah images --format '{{.Name}}:{{.Tag}} {{.Size}}' | grep -E "prrd-(serve|train):$version" | sed 's/^/images: size /'
