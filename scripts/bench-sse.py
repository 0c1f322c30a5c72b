#!/usr/bin/env python3
"""Many pages watching one job: N clients on GET /v1/jobs/{id}/events of one `autorecon serve`
while a small generated capture runs through the pipeline. Prints, per change of the job,
how long after the change (its updated_at, the event id) the clients received it, and the
server's resident memory before and at its peak.

    scripts/bench-sse.py [--clients 500] [--binary target/debug/autorecon]

Nothing but the standard library; the clients are asyncio connections speaking HTTP/1.1.
"""
import argparse
import asyncio
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request


def rss_kib(pid, field):
    with open(f"/proc/{pid}/status") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return 0


async def client(host, port, path, key, received):
    reader, writer = await asyncio.open_connection(host, port)
    writer.write(
        f"GET {path} HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {key}\r\n"
        "Accept: text/event-stream\r\n\r\n".encode()
    )
    await writer.drain()
    buffer = b""
    while True:
        chunk = await reader.read(65536)
        if not chunk:
            break
        now = time.time()
        buffer += chunk
        while b"\n\n" in buffer:
            block, buffer = buffer.split(b"\n\n", 1)
            lines = block.decode(errors="replace").splitlines()
            fields = dict(line.split(":", 1) for line in lines if ":" in line and not line.startswith(":"))
            if "id" in fields:
                received.append((int(fields["id"].strip()), now, fields.get("event", "").strip()))
                if fields.get("event", "").strip() == "end":
                    writer.close()
                    return


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--clients", type=int, default=500)
    parser.add_argument("--binary", default="target/debug/autorecon")
    args = parser.parse_args()
    binary = os.path.abspath(args.binary)
    with tempfile.TemporaryDirectory() as data:
        created = subprocess.run(
            [binary, "keys", "create", "--name", "bench", "--rate", "0", "--max-active-jobs", "0", "--data-dir", data],
            check=True, capture_output=True, text=True,
        )
        key = created.stdout.strip().splitlines()[-1]
        scene = os.path.join(data, "scene")
        subprocess.run(
            [binary, "synth", "--out", scene, "--seed", "3", "--frames", "16", "--size", "160x120"],
            check=True, capture_output=True,
        )
        server = subprocess.Popen(
            [binary, "serve", "--data-dir", data, "--bind", "127.0.0.1:0"],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
            env={**os.environ, "AUTORECON_LOG": "warn", "AUTORECON_MAX_CONNECTIONS": str(args.clients + 64)},
        )
        try:
            base = None
            for line in server.stdout:
                if line.startswith("listening on "):
                    base = line.split("listening on ", 1)[1].strip()
                    break
            host, port = base.removeprefix("http://").split(":")
            boundary = "benchboundary"
            video = open(os.path.join(scene, "video.mp4"), "rb").read()
            body = (
                f"--{boundary}\r\nContent-Disposition: form-data; name=\"options\"\r\n\r\n"
                '{"preset":"preview","iterations":60}\r\n'
                f"--{boundary}\r\nContent-Disposition: form-data; name=\"video\"; filename=\"v.mp4\"\r\n"
                "Content-Type: video/mp4\r\n\r\n"
            ).encode() + video + f"\r\n--{boundary}--\r\n".encode()
            request = urllib.request.Request(
                f"{base}/v1/jobs", data=body, method="POST",
                headers={"Authorization": f"Bearer {key}", "Content-Type": f"multipart/form-data; boundary={boundary}"},
            )
            job = json.load(urllib.request.urlopen(request))
            idle = rss_kib(server.pid, "VmRSS")
            streams = [[] for _ in range(args.clients)]

            async def run():
                path = f"/v1/jobs/{job['id']}/events"
                await asyncio.gather(*(client(host, int(port), path, key, s) for s in streams))

            started = time.time()
            asyncio.run(run())
            peak = rss_kib(server.pid, "VmHWM")
        finally:
            server.terminate()
            server.wait()
    by_change = {}
    for stream in streams:
        for change, at, kind in stream:
            by_change.setdefault((kind, change), []).append(at - change / 1000)
    complete = [c for c, lags in by_change.items() if len(lags) == args.clients]
    lags = [lag for c in complete for lag in by_change[c]]
    worst = [max(by_change[c]) for c in complete]
    ended = sum(1 for s in streams if s and s[-1][2] == "end")
    print(f"clients {args.clients}, ended with the job {ended}, wall {time.time() - started:.1f} s")
    steps = sum(1 for kind, _ in complete if kind == "transition")
    print(
        f"changes seen by every client {len(complete)} of {len(by_change)} "
        f"({steps} of them steps of the job's history)"
    )
    if lags:
        print(
            "delay from change to client: median {:.3f} s, p99 {:.3f} s, max {:.3f} s; "
            "median of each change's slowest client {:.3f} s".format(
                statistics.median(lags),
                sorted(lags)[int(0.99 * (len(lags) - 1))],
                max(lags),
                statistics.median(worst),
            )
        )
    print(f"server RSS before the clients {idle / 1024:.1f} MiB, peak {peak / 1024:.1f} MiB")
    return 0 if ended == args.clients else 1


if __name__ == "__main__":
    sys.exit(main())
