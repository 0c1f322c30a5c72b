#!/usr/bin/env bash
# Runs every test of the workspace with cargo-nextest, with the services the tests need:
#
#   PostgreSQL  AUTORECON_TEST_POSTGRES_URL when set; otherwise a throwaway cluster (initdb
#               in a temporary folder, on a free loopback port), removed afterwards
#   S3          AUTORECON_TEST_S3_ENDPOINT when set; otherwise moto_server on a free
#               loopback port, stopped afterwards
#
#   scripts/test.sh                       every test
#   scripts/test.sh -p autorecon-jobs     one crate
#   scripts/test.sh claim                 tests whose name contains "claim"
#   scripts/test.sh --without postgres    leave out the tests that need PostgreSQL (or s3);
#                                         nextest lists them as skipped. Refused under CI=true
#
# A test whose service or tool (PostgreSQL, S3, COLMAP, ffmpeg, a Vulkan adapter) is missing
# fails and says what is missing; scripts/setup.sh installs the tools.
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."

say() { printf 'test.sh: %s\n' "$*" >&2; }

without=()
passthrough=()
while [ "$#" -gt 0 ]; do
    case "$1" in
        --without)
            [ "$#" -ge 2 ] || {
                say "--without takes postgres or s3"
                exit 2
            }
            IFS=, read -ra names <<<"$2"
            without+=("${names[@]}")
            shift 2
            ;;
        --without=*)
            IFS=, read -ra names <<<"${1#--without=}"
            without+=("${names[@]}")
            shift
            ;;
        *)
            passthrough+=("$1")
            shift
            ;;
    esac
done

skip_postgres=0
skip_s3=0
for name in "${without[@]}"; do
    case "$name" in
        postgres) skip_postgres=1 ;;
        s3) skip_s3=1 ;;
        *)
            say "--without: unknown service $name (postgres, s3)"
            exit 2
            ;;
    esac
done
if [ "${#without[@]}" -gt 0 ] && [ "${CI:-}" = "true" ]; then
    say "--without is refused under CI=true: CI runs every test"
    exit 2
fi

if ! cargo nextest --version >/dev/null 2>&1; then
    say "cargo-nextest not found: run scripts/setup.sh, which installs it"
    exit 1
fi

free_port() {
    python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1]); s.close()'
}

scratch=$(mktemp -d "${TMPDIR:-/tmp}/autorecon-test.XXXXXX")
pg_dir=""
pg_bin=""
moto_pid=""
as_postgres=()
# shellcheck disable=SC2317 # called by the EXIT trap
cleanup() {
    if [ -n "$moto_pid" ] && kill -0 "$moto_pid" 2>/dev/null; then
        kill "$moto_pid" 2>/dev/null || true
        wait "$moto_pid" 2>/dev/null || true
    fi
    if [ -n "$pg_dir" ] && [ -f "$pg_dir/data/postmaster.pid" ]; then
        "${as_postgres[@]}" "$pg_bin/pg_ctl" -D "$pg_dir/data" -m immediate -w stop >/dev/null 2>&1 || true
    fi
    rm -rf "$scratch"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# --- PostgreSQL -------------------------------------------------------------------------
start_postgres() {
    local initdb
    initdb=$(command -v initdb 2>/dev/null || ls /usr/lib/postgresql/*/bin/initdb 2>/dev/null | sort -V | tail -1 || true)
    if [ -z "$initdb" ] || [ ! -x "$initdb" ]; then
        say "PostgreSQL's initdb not found: run scripts/setup.sh (Debian package postgresql), set AUTORECON_TEST_POSTGRES_URL, or pass --without postgres"
        exit 1
    fi
    pg_bin=$(dirname "$(readlink -f "$initdb")")
    pg_dir="$scratch/postgres"
    mkdir -p "$pg_dir"
    # initdb refuses to run as root: the cluster belongs to the postgres user then.
    if [ "$(id -u)" -eq 0 ]; then
        if ! id postgres >/dev/null 2>&1; then
            say "running as root without a postgres user to own the test cluster: run scripts/setup.sh"
            exit 1
        fi
        chown postgres: "$pg_dir"
        chmod 755 "$scratch"
        as_postgres=(runuser -u postgres --)
    fi
    local port
    port=$(free_port)
    "${as_postgres[@]}" "$pg_bin/initdb" -D "$pg_dir/data" -U postgres -A trust -E UTF8 --no-sync \
        >"$pg_dir/initdb.log" 2>&1 || {
        say "initdb failed; its log:"
        cat "$pg_dir/initdb.log" >&2
        exit 1
    }
    "${as_postgres[@]}" "$pg_bin/pg_ctl" -D "$pg_dir/data" -l "$pg_dir/server.log" -w -t 60 \
        -o "-c listen_addresses=127.0.0.1 -p $port -k $pg_dir -c fsync=off -c max_connections=200" \
        start >/dev/null || {
        say "PostgreSQL did not start; its log:"
        cat "$pg_dir/server.log" >&2
        exit 1
    }
    "$pg_bin/psql" -h 127.0.0.1 -p "$port" -U postgres -d postgres -qc "CREATE DATABASE test"
    export AUTORECON_TEST_POSTGRES_URL="postgres://postgres@127.0.0.1:$port/test"
    say "started PostgreSQL for the tests: $AUTORECON_TEST_POSTGRES_URL"
}

# --- S3 (moto) --------------------------------------------------------------------------
start_moto() {
    local moto
    if command -v moto_server >/dev/null 2>&1; then
        moto=(moto_server)
    elif python3 -c 'import moto.server' >/dev/null 2>&1; then
        moto=(python3 -m moto.server)
    else
        say "moto_server not found: run scripts/setup.sh (pip moto[server]), set AUTORECON_TEST_S3_ENDPOINT, or pass --without s3"
        exit 1
    fi
    local port
    port=$(free_port)
    "${moto[@]}" -H 127.0.0.1 -p "$port" </dev/null >"$scratch/moto.log" 2>&1 &
    moto_pid=$!
    for _ in $(seq 1 120); do
        if ! kill -0 "$moto_pid" 2>/dev/null; then
            break
        fi
        if curl -s -o /dev/null --max-time 2 "http://127.0.0.1:$port/"; then
            export AUTORECON_TEST_S3_ENDPOINT="http://127.0.0.1:$port"
            say "started moto for the tests: $AUTORECON_TEST_S3_ENDPOINT"
            return
        fi
        sleep 0.5
    done
    say "moto_server did not start on port $port; its log:"
    cat "$scratch/moto.log" >&2 || true
    exit 1
}

profile=default
if [ "$skip_postgres" -eq 1 ] && [ "$skip_s3" -eq 1 ]; then
    profile=without-services
elif [ "$skip_postgres" -eq 1 ]; then
    profile=without-postgres
elif [ "$skip_s3" -eq 1 ]; then
    profile=without-s3
fi
if [ "$skip_postgres" -eq 1 ]; then
    say "leaving out the tests that need PostgreSQL (listed as skipped)"
elif [ -z "${AUTORECON_TEST_POSTGRES_URL:-}" ]; then
    start_postgres
fi
if [ "$skip_s3" -eq 1 ]; then
    say "leaving out the tests that need S3 (listed as skipped)"
elif [ -z "${AUTORECON_TEST_S3_ENDPOINT:-}" ]; then
    start_moto
fi
if [ -n "${AUTORECON_TEST_S3_ENDPOINT:-}" ]; then
    export AWS_ACCESS_KEY_ID="${AWS_ACCESS_KEY_ID:-test}"
    export AWS_SECRET_ACCESS_KEY="${AWS_SECRET_ACCESS_KEY:-test}"
    export AWS_REGION="${AWS_REGION:-us-east-1}"
    export AWS_ALLOW_HTTP="${AWS_ALLOW_HTTP:-true}"
fi

for tool in ffmpeg ffprobe colmap; do
    command -v "$tool" >/dev/null 2>&1 || say "warning: $tool is missing, the tests that need it will fail (scripts/setup.sh installs it)"
done

# The whole workspace, unless packages are named (cargo lets -p narrow nothing when
# --workspace is also given).
scope=(--workspace)
for arg in "${passthrough[@]}"; do
    case "$arg" in
        --) break ;;
        -p | -p?* | --package | --package=*)
            scope=()
            break
            ;;
    esac
done

# The `test` cargo profile (Cargo.toml); the nextest profile leaves out what --without named
# (.config/nextest.toml). Not exec'd: the services stop when it ends.
set +e
cargo nextest run "${scope[@]}" --cargo-profile test --profile "$profile" --no-fail-fast "${passthrough[@]}"
status=$?
set -e
exit "$status"
