#!/usr/bin/env bash
# Builds prr's C++ client library with its tests (CMake, Debian's gRPC), installs it into a
# temporary prefix and builds the examples of docs/cpp-client.md against it with
# find_package(prr), then runs the tests (the examples among them) against a real prrd: $PRRD, or
# $CARGO_TARGET_DIR/debug/prrd, or target/debug/prrd. Each test starts its own daemon on a free
# loopback port with a copy of the shipped models/. PRR_CPP_BUILD_DIR chooses the build folder;
# arguments name the tests to run (all by default).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
build="${PRR_CPP_BUILD_DIR:-$here/build}"
prrd="${PRRD:-${CARGO_TARGET_DIR:-$repo/target}/debug/prrd}"
case "$prrd" in /*) ;; *) prrd="$PWD/$prrd" ;; esac
if [ ! -x "$prrd" ]; then
  echo "run-tests: no prrd at $prrd: build it (cargo build -p prr-server --bin prrd) or set PRRD" >&2
  exit 1
fi
command -v openssl >/dev/null || { echo "run-tests: openssl is needed for the TLS test (apt-get install openssl)" >&2; exit 1; }

cmake -S "$here" -B "$build" -DCMAKE_BUILD_TYPE=Release -DPRR_BUILD_TESTS=ON > /dev/null
cmake --build "$build" -j "$(nproc)"

work="$(mktemp -d "${TMPDIR:-/tmp}/prr-cpp-tests.XXXXXX")"
trap 'rm -rf "$work"' EXIT
# find_package(prr) from an installed copy: the examples build and link against it.
cmake --install "$build" --prefix "$work/prefix" > /dev/null
cmake -S "$here/examples" -B "$build/examples" -DCMAKE_PREFIX_PATH="$work/prefix" > /dev/null
cmake --build "$build/examples" -j "$(nproc)"
# A self-signed certificate for `localhost`, its own CA.
openssl req -x509 -newkey rsa:2048 -nodes -days 1 -subj /CN=localhost -addext subjectAltName=DNS:localhost \
  -keyout "$work/key.pem" -out "$work/cert.pem" 2> /dev/null
"$build/prr-client-tests" --prrd "$prrd" --models "$repo/models" --work "$work" \
  --tls-cert "$work/cert.pem" --tls-key "$work/key.pem" --examples "$build/examples" "$@"
