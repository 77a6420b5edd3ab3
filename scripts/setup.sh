#!/usr/bin/env bash
# One-time set-up for a checkout: a cached Python venv with the pinned torch (libtorch for tch) and
# onnxruntime (the shared library ort loads), linked into `.lmsc/` where `.cargo/config.toml` expects it.
#
# The venv is ~4.8 GB, so it lives outside the checkout and is shared by every clone:
#   LMSC_CACHE (default: $XDG_CACHE_HOME/lmsc or ~/.cache/lmsc) / venv
# Re-running is cheap: an existing venv with the right versions is reused.
set -euo pipefail

TORCH_VERSION=2.13.0
ORT_VERSION=1.31.1

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cache="${LMSC_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/lmsc}"
venv="$cache/venv"
python="${PYTHON:-python3}"

have_versions() {
  "$venv/bin/python" - "$TORCH_VERSION" "$ORT_VERSION" <<'PY' 2>/dev/null
import sys, importlib.metadata as m
want = {"torch": sys.argv[1], "onnxruntime": sys.argv[2]}
ok = all(m.version(k).split("+")[0] == v for k, v in want.items())
m.version("onnx"); m.version("numpy")
sys.exit(0 if ok else 1)
PY
}

mkdir -p "$cache"
# One set-up at a time per cache (two clones set up at once would corrupt the venv).
exec 9>"$cache/.setup.lock"
flock 9

# `.complete` is written last, so an interrupted install is never mistaken for a good one.
if [ -f "$venv/.complete" ] && have_versions; then
  echo "setup: reusing $venv"
else
  echo "setup: creating $venv (torch==$TORCH_VERSION, onnxruntime==$ORT_VERSION; ~4.8 GB, a few minutes)"
  rm -rf "$venv"
  "$python" -m venv "$venv"
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check \
    "torch==$TORCH_VERSION" "onnxruntime==$ORT_VERSION" numpy onnx
  have_versions || { echo "setup: installed versions do not match the pins" >&2; exit 1; }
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
