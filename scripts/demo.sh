#!/usr/bin/env bash
# One command from a fresh clone to a finished job on the embedded default (SQLite and
# local files in a temporary folder, API and worker in one process):
#
#   scripts/demo.sh              the sample capture in samples/capture/ (scored at the end)
#   scripts/demo.sh clip.mp4     your own video (or a .zip of JPEG/PNG frames)
#
# It installs what is missing and builds the release binary (scripts/setup.sh), starts
# `autorecon serve` on a free loopback port, creates an API key, uploads the clip, prints
# the job's state every second until it ends, downloads every artifact into
# <dir>/result/, and stops the server.
#
# Environment:
#   AUTORECON_BIN   binary to run instead of target/release/autorecon (skips the build)
#   DEMO_DIR        folder to use instead of a new temporary one
#   DEMO_OPTIONS    the job's options JSON (default {"preset":"preview"})
#   DEMO_TIMEOUT    seconds to wait for the job (default 3600)
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."
root=$(pwd)

bin="${AUTORECON_BIN:-}"
# The demo runs the embedded default in its own folder: the caller's settings
# (AUTORECON_DATABASE_URL, AUTORECON_CONFIG, ...) must not send it elsewhere. The log
# filter AUTORECON_LOG is kept.
while IFS= read -r var; do
    [ "$var" = AUTORECON_LOG ] || unset "$var"
done < <(compgen -e | grep '^AUTORECON_' || true)

say() { printf 'demo: %s\n' "$*" >&2; }
die() {
    say "$*"
    exit 1
}

if [ $# -gt 1 ]; then
    die "usage: scripts/demo.sh [VIDEO or ZIP]"
fi
if [ $# -eq 1 ]; then
    case "$1" in
        -h | --help)
            sed -n '2,18p' "$0" | sed 's/^# \{0,1\}//'
            exit 0
            ;;
    esac
    [ -f "$1" ] || die "$1 is not a file"
fi
input="${1:-}"
if [ -n "$input" ]; then
    input=$(cd "$(dirname "$input")" && pwd)/$(basename "$input")
fi

if [ -n "$bin" ]; then
    scripts/setup.sh --no-build
else
    scripts/setup.sh
    bin="$root/target/release/autorecon"
fi
case "$bin" in
    /*) ;;
    *) bin="$root/$bin" ;;
esac
[ -x "$bin" ] || die "$bin is not an executable"

dir="${DEMO_DIR:-$(mktemp -d "${TMPDIR:-/tmp}/autorecon-demo.XXXXXX")}"
mkdir -p "$dir"
dir=$(cd "$dir" && pwd)
options="${DEMO_OPTIONS:-}"
[ -n "$options" ] || options='{"preset":"preview"}'
timeout_s="${DEMO_TIMEOUT:-3600}"

server_pid=""
stop_server() {
    if [ -n "$server_pid" ] && kill -0 "$server_pid" 2>/dev/null; then
        kill -TERM "$server_pid" 2>/dev/null || true
        for _ in $(seq 1 100); do
            kill -0 "$server_pid" 2>/dev/null || break
            sleep 0.1
        done
        kill -KILL "$server_pid" 2>/dev/null || true
        wait "$server_pid" 2>/dev/null || true
    fi
    server_pid=""
}
trap stop_server EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# --- the clip ---------------------------------------------------------------------------
if [ -z "$input" ]; then
    # The sample capture shipped with the repository (samples/README.md says how it was made).
    input="$root/samples/capture/video.mp4"
    [ -f "$input" ] || die "$input is missing from this checkout"
fi
case "$input" in
    *.zip | *.ZIP) part=images ;;
    *) part=video ;;
esac

# --- the server -------------------------------------------------------------------------
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1]); s.close()')
base="http://127.0.0.1:$port"
log="$dir/server.log"
say "starting autorecon serve on $base (data in $dir, log in $log)"
"$bin" serve --data-dir "$dir" --bind "127.0.0.1:$port" </dev/null >"$log" 2>&1 &
server_pid=$!
for _ in $(seq 1 300); do
    kill -0 "$server_pid" 2>/dev/null || {
        tail -n 20 "$log" >&2 || true
        server_pid=""
        die "the server exited; see $log"
    }
    curl -fsS -o /dev/null --max-time 2 "$base/healthz" 2>/dev/null && break
    sleep 0.1
done
curl -fsS -o /dev/null --max-time 2 "$base/readyz" || die "the server does not answer on $base; see $log"

create_key() {
    "$bin" keys create --name "$1" --data-dir "$dir" 2>"$dir/keys.log"
}
# A reused DEMO_DIR already has a key named demo: make another.
if ! created_key=$(create_key demo) && ! created_key=$(create_key "demo-$(date +%s)"); then
    cat "$dir/keys.log" >&2
    die "cannot create an api key"
fi
key=$(tail -n 1 <<<"$created_key")
[ -n "$key" ] || die "autorecon keys create printed no key"
auth=(-H "Authorization: Bearer $key")

# --- upload -----------------------------------------------------------------------------
say "uploading $input as $part with options $options"
created=$(curl -sS "${auth[@]}" -w '\n%{http_code}' \
    -F "$part=@$input" --form-string "options=$options" "$base/v1/jobs")
status=${created##*$'\n'}
body=${created%$'\n'*}
if [ "$status" != 201 ]; then
    die "upload refused with HTTP $status: $body"
fi
id=$(jq -r .id <<<"$body")
say "job $id"

# --- wait -------------------------------------------------------------------------------
deadline=$(($(date +%s) + timeout_s))
while :; do
    job=$(curl -fsS "${auth[@]}" "$base/v1/jobs/$id") || die "cannot read job $id"
    jq -r '"\(.state)\t\(.stage // "-")\t\((.progress * 100 | floor))%\t\(.message)"' <<<"$job"
    state=$(jq -r .state <<<"$job")
    case "$state" in
        succeeded | failed | canceled) break ;;
    esac
    if [ "$(date +%s)" -ge "$deadline" ]; then
        die "job $id is still $state after ${timeout_s}s"
    fi
    sleep 1
done

# --- results ----------------------------------------------------------------------------
result="$dir/result"
mkdir -p "$result"
count=0
while IFS=$'\t' read -r name url; do
    [ -n "$name" ] || continue
    case "/$name/" in
        */../* | */./* | //*) say "skipping artifact with an odd name: $name"; continue ;;
    esac
    mkdir -p "$(dirname "$result/$name")"
    curl -fsS "${auth[@]}" -o "$result/$name" "$base$url" || die "cannot download $name"
    count=$((count + 1))
done < <(jq -r '.artifacts[] | "\(.name)\t\(.url)"' <<<"$job")

stop_server

if [ "$state" != succeeded ]; then
    jq -r '"job \(.id) \(.state)" + (if .error then ": \(.error.code): \(.error.message)" else "" end)' <<<"$job" >&2
    [ "$count" -eq 0 ] || say "$count artifacts in $result"
    exit 1
fi
say "job $id succeeded; $count artifacts in $result:"
scene=""
[ -n "${1:-}" ] || scene="$root/samples/capture"
for entry in "$result"/*; do
    if [ -d "$entry" ]; then
        printf '  %10s  %s/\n' "$(find "$entry" -type f | wc -l) files" "$entry"
    elif [ -f "$entry" ]; then
        printf '  %10s  %s\n' "$(wc -c <"$entry" | tr -d ' ') B" "$entry"
    fi
done
if [ -n "$scene" ]; then
    say "scores against the sample's ground truth:"
    "$bin" eval --scene "$scene" --result "$result"
fi
