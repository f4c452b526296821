# Environment for tests and runs: sourced by scripts/test and scripts/measure.
# ONNX Runtime is loaded at run time (ort's load-dynamic) from the venv's wheel.
_ogs_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
if [ -z "${ORT_DYLIB_PATH:-}" ]; then
  _ogs_ort=$(ls "$_ogs_root"/.venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* 2>/dev/null | head -n 1 || true)
  [ -n "$_ogs_ort" ] && export ORT_DYLIB_PATH="$_ogs_ort"
fi
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp/xdg-$(id -u)}
mkdir -p -m 700 "$XDG_RUNTIME_DIR"
export OGS_PYTHON="$_ogs_root/.venv/bin/python"
