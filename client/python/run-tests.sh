#!/usr/bin/env bash
# Sets up and runs prr-client's checks: a venv at ${PRR_CACHE:-~/.cache/prr}/venv (created once,
# reused), prr-client[gym] with pytest and mypy from PyPI, then `mypy --strict` on the package and
# pytest on tests/. PRR_PRRD (default ${CARGO_TARGET_DIR:-target}/debug/prrd of the repository)
# is the daemon the Policy and remote tests start; they skip, saying why, without it.
# PRR_REQUIRE_DAEMON=1 (as `make test` sets it) fails instead of skipping when PRR_PRRD is missing.
# Extra arguments go to pytest (e.g. ./run-tests.sh -k attach); `--setup-only` stops after the install.
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
repo=$(cd "$here/../.." && pwd)
cache=${PRR_CACHE:-$HOME/.cache/prr}
venv=$cache/venv
python=${PYTHON:-python3}

apt_install() {
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "run-tests.sh: installing $* with apt-get" >&2
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null
    else
        echo "run-tests.sh: $python needs $* (as root: apt-get install $*)" >&2
        exit 1
    fi
}
if [ -x "$venv/bin/python" ] && ! "$venv/bin/python" -m pip --version >/dev/null 2>&1; then
    echo "run-tests.sh: $venv is incomplete (no pip); creating it again" >&2
    rm -rf "$venv"
fi
if [ ! -x "$venv/bin/python" ]; then
    command -v "$python" >/dev/null || apt_install python3 python3-venv
    # Debian ships venv's pip bootstrap (ensurepip) separately, in python3-venv.
    "$python" -c 'import ensurepip, venv' 2>/dev/null || apt_install python3-venv
fi
if [ ! -x "$venv/bin/python" ]; then
    mkdir -p "$cache"
    "$python" -m venv "$venv"
fi
pip=("$venv/bin/python" -m pip --disable-pip-version-check -q)
# The build needs setuptools and grpcio-tools; installing them into the venv once lets every
# later run build without an isolated build environment (the users' `pip install
# ./client/python` builds in one).
"${pip[@]}" install "setuptools>=64" "grpcio-tools>=1.60" wheel pytest mypy grpc-stubs types-protobuf
# pip rebuilds a local folder on every install: the stubs always match proto/.
"${pip[@]}" install --no-build-isolation "$here[gym]"

# `run-tests.sh --setup-only`: the venv and the package, nothing run (make bench-remote).
if [ "${1:-}" = --setup-only ]; then
    exit 0
fi
# mypy on the installed package (its generated stubs exist only there), from outside the source.
(cd "$venv" && "$venv/bin/python" -m mypy --config-file "$here/pyproject.toml" -p prr_client)

target=${CARGO_TARGET_DIR:-target}
case "$target" in /*) ;; *) target=$repo/$target ;; esac
export PRR_PRRD=${PRR_PRRD:-$target/debug/prrd}
# `make test` sets PRR_REQUIRE_DAEMON=1: there the daemon tests must run, not skip.
if [ "${PRR_REQUIRE_DAEMON:-0}" = 1 ] && [ ! -x "$PRR_PRRD" ]; then
    echo "run-tests.sh: PRR_PRRD=$PRR_PRRD is not an executable file (cargo build -p prr-server --bin prrd)" >&2
    exit 1
fi
cd "$here"
exec "$venv/bin/python" -m pytest -q -rs -p no:cacheprovider tests "$@"
