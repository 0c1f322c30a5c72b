#!/usr/bin/env bash
# API benchmarks on the embedded default (release build):
#  1. upload throughput of a 1 GiB video against dd of the same bytes to the same disk,
#     with the server's peak RSS;
#  2. GET /v1/jobs/{id} under 200 concurrent connections with wrk: requests/s and latency.
# Prints numbers; asserts nothing. Usage: scripts/bench-api.sh [WORK_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${AUTORECON_BIN:-target/release/autorecon}
[ -x "$bin" ] || cargo build --release -p autorecon-cli
command -v wrk >/dev/null || { echo "wrk is missing: run scripts/setup.sh" >&2; exit 1; }
work=${1:-$(mktemp -d /var/tmp/autorecon-bench.XXXXXX)}
mkdir -p "$work"
calc() { python3 -c "print(round($1, 2))"; }
data="$work/data"
rm -rf "$data"
clip="$work/clip-1g.mkv"
if [ ! -f "$clip" ]; then
  # Raw 1280x720 frames in Matroska: 1 GiB that ffprobe accepts as a video.
  ffmpeg -v error -y -f lavfi -i testsrc2=size=1280x720:rate=30 -frames:v 777 \
    -c:v rawvideo -pix_fmt yuv420p "$clip"
fi
bytes=$(stat -c %s "$clip")
echo "machine: $(nproc) cores, $(free -g | awk '/Mem:/ {print $2}') GiB, $(uname -m)"
echo "clip: $clip ($bytes bytes)"

sync
start=$(date +%s.%N)
dd if="$clip" of="$work/dd-copy" bs=1M status=none
end=$(date +%s.%N)
dd_s=$(calc "$end - $start")
rm -f "$work/dd-copy"
echo "dd: $(calc "$bytes / $dd_s / 1048576") MiB/s ($dd_s s)"

key=$(AUTORECON_MAX_UPLOAD_BYTES=$((2 * 1024 * 1024 * 1024)) "$bin" keys create --name bench --rate 0 --max-active-jobs 0 --data-dir "$data" 2>/dev/null | tail -n 1)
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
# No worker picks the job up: the upload alone is measured.
"$bin" server --data-dir "$data" --bind "127.0.0.1:$port" >"$work/server.out" 2>"$work/server.log" &
pid=$!
trap 'kill $pid 2>/dev/null || true' EXIT
for _ in $(seq 1 100); do curl -fs "http://127.0.0.1:$port/healthz" >/dev/null && break; sleep 0.1; done
base_rss=$(awk '/VmRSS/ {print $2}' /proc/$pid/status)
sync
out=$(curl -s -o "$work/upload.json" -w '%{http_code} %{time_total}' \
  -H "Authorization: Bearer $key" -F "video=@$clip" "http://127.0.0.1:$port/v1/jobs")
read -r code total <<<"$out"
peak_rss=$(awk '/VmHWM/ {print $2}' /proc/$pid/status)
echo "upload: http $code, $(calc "$bytes / $total / 1048576") MiB/s from the first byte sent to the 201 answer, probe and store included ($total s)"
echo "upload vs dd: $(calc "100 * $dd_s / $total") %"
echo "server rss: $((base_rss / 1024)) MB idle, peak $((peak_rss / 1024)) MB"
id=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["id"])' "$work/upload.json")

echo "wrk: GET /v1/jobs/$id, 200 connections, 2 threads, 20 s"
wrk -t2 -c200 -d20s --latency -H "Authorization: Bearer $key" "http://127.0.0.1:$port/v1/jobs/$id" | tee "$work/wrk.txt"
kill $pid
wait $pid 2>/dev/null || true
