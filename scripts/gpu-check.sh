#!/usr/bin/env bash
# The GPU path on a machine with a GPU: what the machine offers, the parity tests of the
# kernels against the CPU ops, and the kernel benchmark beside the CPU path.
#
#   scripts/gpu-check.sh --build   here, with cargo: builds the parity-test and benchmark
#                                  executables into target/gpu-check/, with the Vulkan loader
#                                  beside them (a bare GPU machine may not have libvulkan)
#   scripts/gpu-check.sh           on the GPU machine, from a copy of the working tree with
#                                  target/gpu-check/ in it; needs no cargo and no network.
#                                  Prints the driver, the Vulkan ICDs and the CUDA libraries,
#                                  runs the parity tests with AUTORECON_DEVICE=gpu, then the
#                                  kernel benchmark, then `autorecon bench` on the GPU worker
#                                  setting beside the CPU one when ffmpeg and COLMAP are there.
#
# Exits non-zero when a parity test fails or no adapter opens.
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."
out=target/gpu-check

say() { printf 'gpu-check: %s\n' "$*" >&2; }

if [ "${1:-}" = "--build" ]; then
    mkdir -p "$out/lib"
    cargo test --profile test -p autorecon-neus-gpu --tests --benches --no-run \
        --message-format=json-render-diagnostics >"$out/build.json"
    python3 - "$out" <<'PY'
import json, shutil, sys
out = sys.argv[1]
for line in open(f"{out}/build.json"):
    msg = json.loads(line)
    if msg.get("reason") == "compiler-artifact" and msg.get("executable"):
        name = msg["target"]["name"]
        if msg["target"]["kind"] in (["test"], ["bench"]) and name in ("parity", "kernels"):
            shutil.copy(msg["executable"], f"{out}/{name}")
            print(f"gpu-check: {out}/{name}")
PY
    loader=$(ldconfig -p | awk '/libvulkan\.so\.1 / {print $NF; exit}')
    if [ -n "$loader" ]; then
        cp -L "$loader" "$out/lib/libvulkan.so.1"
    fi
    for binary in target/release/autorecon target/debug/autorecon; do
        if [ -x "$binary" ]; then
            cp "$binary" "$out/autorecon"
            break
        fi
    done
    ls -l "$out"
    exit 0
fi

[ -x "$out/parity" ] && [ -x "$out/kernels" ] || {
    say "no $out/parity or $out/kernels: run scripts/gpu-check.sh --build first (where cargo is)"
    exit 2
}

echo "== machine"
uname -a
nproc
free -g | head -2
echo "== driver"
if command -v nvidia-smi >/dev/null; then
    nvidia-smi --query-gpu=name,driver_version,memory.total,compute_cap --format=csv || nvidia-smi
else
    echo "no nvidia-smi"
fi
echo "== vulkan"
ldconfig -p | grep -E 'libvulkan\.so|libGLX_nvidia|libnvidia-glvk' || echo "no vulkan loader or nvidia vulkan driver in ldconfig"
icds=()
for dir in /usr/share/vulkan/icd.d /etc/vulkan/icd.d /usr/local/share/vulkan/icd.d; do
    for f in "$dir"/*.json; do
        [ -e "$f" ] && icds+=("$f") && echo "icd $f: $(tr -d '\n ' <"$f" | head -c 200)"
    done
done
if ! ldconfig -p | grep -q 'libvulkan\.so\.1 '; then
    say "no system vulkan loader: using the one built beside the tests"
    export LD_LIBRARY_PATH="$PWD/$out/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
fi
if ! printf '%s\n' "${icds[@]}" | grep -qi nvidia && ldconfig -p | grep -q 'libGLX_nvidia\.so\.0'; then
    # The NVIDIA driver is there without its ICD file: point the loader at it.
    mkdir -p "$out/icd"
    cat >"$out/icd/nvidia_icd.json" <<'JSON'
{"file_format_version": "1.0.0", "ICD": {"library_path": "libGLX_nvidia.so.0", "api_version": "1.3"}}
JSON
    export VK_ICD_FILENAMES="$PWD/$out/icd/nvidia_icd.json"
    say "wrote $VK_ICD_FILENAMES for the nvidia driver"
fi
if command -v vulkaninfo >/dev/null; then
    vulkaninfo --summary 2>/dev/null | sed -n '/Devices:/,$p' || true
fi
echo "== cuda"
ldconfig -p | grep -E 'libcuda\.so|libcudart|libnvrtc|libcublas' || echo "no cuda libraries in ldconfig"

echo "== parity tests (AUTORECON_DEVICE=gpu)"
AUTORECON_DEVICE=gpu "$out/parity" --nocapture --test-threads 1

echo "== kernel benchmark (one preview step's parts, gpu beside cpu)"
AUTORECON_DEVICE=gpu "$out/kernels"

echo "== autorecon bench"
if [ -x "$out/autorecon" ] && command -v ffmpeg >/dev/null && command -v colmap >/dev/null; then
    for device in cpu gpu; do
        AUTORECON_DEVICE=$device "$out/autorecon" bench --work "$out/bench-$device" --preset preview
    done
else
    echo "skipped: needs $out/autorecon, ffmpeg and colmap on this machine"
fi
