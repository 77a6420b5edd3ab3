#!/usr/bin/env bash
# One-time set-up for a checkout: a cached Python venv with the pinned torch (libtorch for tch) and
# onnxruntime (the shared library ort loads), linked into `.lmsc/` where `.cargo/config.toml` expects it.
#
# The venv is ~4.8 GB, so it lives outside the checkout and is shared by every clone:
#   LMSC_CACHE (default: $XDG_CACHE_HOME/lmsc or ~/.cache/lmsc) / venv
# Re-running is cheap: an existing venv with the right versions is reused; one that lacks a pin added
# since it was made (or has another version of it) gets the pins installed into it in place, and only
# when that does not give the pinned versions is it made anew.
set -euo pipefail

TORCH_VERSION=2.13.0
ORT_VERSION=1.31.1
# The scripts read and write checkpoints with it (scripts/convert_reference_checkpoint.py, bench_peer.py).
SAFETENSORS_VERSION=0.8.0
# The exporter's golden tests and the peer bench read graphs with onnx; every script uses numpy.
NUMPY_VERSION=2.4.6
ONNX_VERSION=1.23.2
# The ROS 2 node's tests talk to it through Eclipse Cyclone DDS (the DDS of rmw_cyclonedds_cpp, its C
# library inside the wheel); rosbags writes ROS 1 and ROS 2 bags without a ROS install.
CYCLONEDDS_VERSION=11.0.1
ROSBAGS_VERSION=0.11.9

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cache="${LMSC_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/lmsc}"
venv="$cache/venv"
python="${PYTHON:-python3}"

have_versions() {
  "$venv/bin/python" - "$TORCH_VERSION" "$ORT_VERSION" "$SAFETENSORS_VERSION" "$NUMPY_VERSION" "$ONNX_VERSION" \
    "$CYCLONEDDS_VERSION" "$ROSBAGS_VERSION" <<'PY' 2>/dev/null
import sys, importlib.metadata as m
names = ["torch", "onnxruntime", "safetensors", "numpy", "onnx", "cyclonedds", "rosbags"]
want = dict(zip(names, sys.argv[1:]))
ok = all(m.version(k).split("+")[0] == v for k, v in want.items())
sys.exit(0 if ok else 1)
PY
}

pins=("torch==$TORCH_VERSION" "onnxruntime==$ORT_VERSION" "safetensors==$SAFETENSORS_VERSION"
  "numpy==$NUMPY_VERSION" "onnx==$ONNX_VERSION" "cyclonedds==$CYCLONEDDS_VERSION" "rosbags==$ROSBAGS_VERSION")
pip_install() { "$venv/bin/python" -m pip install --quiet --disable-pip-version-check "${pins[@]}"; }

mkdir -p "$cache"
# One set-up at a time per cache (two clones set up at once would corrupt the venv).
exec 9>"$cache/.setup.lock"
flock 9

# `.complete` is written last, so an interrupted install is never mistaken for a good one.
if [ -f "$venv/.complete" ] && have_versions; then
  echo "setup: reusing $venv"
elif [ -f "$venv/.complete" ] && echo "setup: $venv lacks a pinned version; installing ${pins[*]} into it" &&
  pip_install && have_versions; then
  echo "setup: updated $venv"
else
  echo "setup: creating $venv (${pins[*]}; ~4.8 GB, a few minutes)"
  rm -rf "$venv"
  "$python" -m venv "$venv"
  pip_install
  have_versions || { echo "setup: installed versions do not match the pins (${pins[*]})" >&2; exit 1; }
  touch "$venv/.complete"
fi

site="$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
ortlib="$(ls "$site"/onnxruntime/capi/libonnxruntime.so.* | head -n 1)"
[ -f "$site/torch/lib/libtorch_cpu.so" ] || { echo "setup: torch in $venv has no libtorch_cpu.so" >&2; exit 1; }
[ -f "$ortlib" ] || { echo "setup: onnxruntime in $venv has no libonnxruntime.so" >&2; exit 1; }

mkdir -p "$root/.lmsc"
ln -sfn "$venv" "$root/.lmsc/venv"
ln -sfn "$site/torch" "$root/.lmsc/torch"
ln -sfn "$ortlib" "$root/.lmsc/libonnxruntime.so"
echo "setup: linked .lmsc/{venv,torch,libonnxruntime.so} -> $venv"
