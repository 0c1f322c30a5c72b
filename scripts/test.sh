#!/usr/bin/env bash
# Runs the workspace's tests: cargo nextest when installed (scripts/setup.sh installs it),
# cargo test otherwise. Extra arguments are passed through, e.g.
#
#   scripts/test.sh                      every test
#   scripts/test.sh -p autorecon-jobs    one crate
#   scripts/test.sh claim                tests whose name contains "claim"
#
# Tests against PostgreSQL and S3 run only when AUTORECON_TEST_POSTGRES_URL and
# AUTORECON_TEST_S3_ENDPOINT are set (.ci/run sets both); otherwise they print a skip
# message and pass. This script sets neither.
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."

# The whole workspace, unless packages are named (cargo lets -p narrow nothing when
# --workspace is also given).
scope=(--workspace)
for arg in "$@"; do
    case "$arg" in
        --) break ;;
        -p | -p?* | --package | --package=*)
            scope=()
            break
            ;;
    esac
done

if cargo nextest --version >/dev/null 2>&1; then
    # The `test` cargo profile: opt-level 1, the numeric code at 3 (Cargo.toml).
    exec cargo nextest run "${scope[@]}" --cargo-profile test --no-fail-fast "$@"
else
    echo "test.sh: cargo-nextest not found (scripts/setup.sh installs it), using cargo test" >&2
    exec cargo test "${scope[@]}" --no-fail-fast "$@"
fi
