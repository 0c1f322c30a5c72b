#!/usr/bin/env bash
# Installs what AutoRecon needs on Debian/Ubuntu, then builds the release binary.
#
#   scripts/setup.sh             install what is missing, then cargo build --release -p autorecon-cli
#   scripts/setup.sh --no-build  install what is missing only
#
# Idempotent: everything already present is left alone, and apt-get update runs (once) only
# when a package is missing. Runs as root (CI) or through sudo when not root.
set -euo pipefail

usage() {
    sed -n '2,8p' "$0" | sed 's/^# \{0,1\}//'
}

build=1
for arg in "$@"; do
    case "$arg" in
        --no-build) build=0 ;;
        -h | --help)
            usage
            exit 0
            ;;
        *)
            echo "setup.sh: unknown argument $arg" >&2
            usage >&2
            exit 2
            ;;
    esac
done

cd "$(dirname "${BASH_SOURCE[0]}")/.."

say() { printf 'setup: %s\n' "$*" >&2; }

as_root() {
    if [ "$(id -u)" -eq 0 ]; then
        "$@"
    elif command -v sudo >/dev/null 2>&1; then
        sudo "$@"
    else
        say "need root to run: $*"
        say "run this script as root or install sudo"
        exit 1
    fi
}

# Debian packages, each installed only when `dpkg -s` says it is missing.
#   ffmpeg, ffprobe      upload checks and frame extraction
#   colmap               structure from motion (CPU)
#   mesa-vulkan-drivers  lavapipe, a Vulkan CPU adapter for wgpu rendering
#   postgresql           the server scripts/test.sh starts a throwaway cluster of, for the
#                        tests against PostgreSQL
#   wrk                  HTTP benchmarks
#   time                 /usr/bin/time: the hostile-input tests' peak memory per case
#   mount                mount/umount: the full-disk test fills a small tmpfs (run as root)
#   curl, jq             scripts/demo.sh
#   nodejs, npm          the glTF validator of the export tests (only when npm is missing)
#   chromium, chromium-driver
#                        the viewer page's and the CORS tests drive it headless over WebDriver
#   docker-compose       its copy of the Compose schema checks docker-compose.yml (with
#                        python3-yaml and python3-jsonschema, which it brings)
#   blender, python3-numpy
#                        the export tests import mesh.glb and mesh.obj headless (Blender's
#                        glTF importer needs numpy)
#   pkg-config, build-essential, cmake
#                        native build needs; aws-lc-sys (rustls' crypto) builds with cc
#                        on Linux, cmake is kept for its fallback builder
packages=(
    ca-certificates
    curl
    jq
    ffmpeg
    colmap
    mesa-vulkan-drivers
    postgresql
    wrk
    time
    mount
    pkg-config
    build-essential
    cmake
    blender
    python3-numpy
    chromium
    chromium-driver
    docker-compose
)

have_pkg() {
    dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q '^install ok installed$'
}

missing=()
if command -v dpkg-query >/dev/null 2>&1; then
    for pkg in "${packages[@]}"; do
        have_pkg "$pkg" || missing+=("$pkg")
    done
    if ! command -v python3 >/dev/null 2>&1; then
        missing+=(python3)
    fi
    if ! python3 -m pip --version >/dev/null 2>&1 && ! have_pkg python3-pip; then
        missing+=(python3-pip)
    fi
    if ! command -v npm >/dev/null 2>&1; then
        missing+=(nodejs npm)
    fi
else
    # Not Debian: check the commands and let the person install them.
    for tool in ffmpeg ffprobe colmap curl jq python3 npm pkg-config cc; do
        if ! command -v "$tool" >/dev/null 2>&1; then
            say "missing $tool and no dpkg here: install it with your package manager"
            exit 1
        fi
    done
fi

if [ "${#missing[@]}" -gt 0 ]; then
    say "installing ${missing[*]}"
    as_root env DEBIAN_FRONTEND=noninteractive apt-get update -qq
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
else
    say "debian packages present"
fi

# pip_install PACKAGE: system-wide as root or in a virtual environment, else for the user.
pip_install() {
    local pip=(python3 -m pip install --quiet)
    if [ "$(id -u)" -eq 0 ] || [ -n "${VIRTUAL_ENV:-}" ] || [ -n "${PYENV_ROOT:-}" ]; then
        # Debian's own python refuses system-wide installs (PEP 668) unless told otherwise.
        "${pip[@]}" "$1" || "${pip[@]}" --break-system-packages "$1"
    else
        "${pip[@]}" --user "$1" || "${pip[@]}" --user --break-system-packages "$1"
    fi
}

# moto_server: an S3-compatible server for the S3 tests (scripts/test.sh starts it).
if ! command -v moto_server >/dev/null 2>&1; then
    say "installing moto[server] with pip"
    pip_install 'moto[server]'
    if command -v pyenv >/dev/null 2>&1; then
        pyenv rehash || true
    fi
    hash -r
    if ! command -v moto_server >/dev/null 2>&1; then
        say "moto is installed but moto_server is not on PATH (add ~/.local/bin?); .ci/run falls back to python3 -m moto.server"
    fi
else
    say "moto_server present"
fi

# The validators the export tests run: Khronos glTF-Validator (npm, pinned in
# tests/tools/package.json) and Pixar's USD validators (PyPI usd-core).
if [ ! -f tests/tools/node_modules/gltf-validator/package.json ]; then
    say "installing gltf-validator with npm"
    npm ci --prefix tests/tools --no-audit --no-fund --loglevel=error
else
    say "gltf-validator present"
fi
if ! python3 -c 'import openapi_spec_validator' >/dev/null 2>&1; then
    say "installing openapi-spec-validator with pip"
    pip_install 'openapi-spec-validator==0.9.0'
else
    say "openapi-spec-validator present"
fi
if ! python3 -c 'from pxr import UsdValidation' >/dev/null 2>&1; then
    say "installing usd-core with pip"
    pip_install 'usd-core==26.11'
else
    say "usd-core present"
fi

# Rust toolchain: not installed here (rustup is not a package registry); say what to do.
if ! command -v cargo >/dev/null 2>&1; then
    say "cargo not found: install Rust 1.95 or newer (https://rustup.rs) and run this again"
    exit 1
fi

if ! cargo nextest --version >/dev/null 2>&1; then
    say "installing cargo-nextest (a few minutes)"
    cargo install --locked cargo-nextest
else
    say "cargo-nextest present"
fi

if [ "$build" -eq 1 ]; then
    say "building target/release/autorecon"
    cargo build --release -p autorecon-cli
    say "built target/release/autorecon"
fi
