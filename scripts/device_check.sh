#!/usr/bin/env bash
# The GPU check of the fused attention (issue 13), for a lent machine with one CUDA GPU:
# the CUDA tests, then `osp bench --device cuda` (decoder, attention, backbone, backbone runtimes,
# replay, fps; fp32 and bf16 backbones)
# with its tables written to $OUT (or out/). Under 8 minutes on one H100.
# Then TensorRT (issue 27), where `tensorrt` imports or trtexec is on PATH: the shipped model
# through `osp export-onnx`, scripts/build_trt_engine.sh at fp32 and fp16, and each engine's
# outputs against ONNX Runtime's (python -m osp_model.onnx_trt). Not run yet: no GPU lent so far.
#
#   OUT=/tmp/out PYTHON=python3 bash scripts/device_check.sh
#
# It needs a Python with a CUDA build of torch (Triton comes with it) and osp's own small
# requirements (numpy, pyyaml, pillow, pytest); it installs nothing. The replay table also
# needs the ROS 2 wheels and the bag libraries (`make setup`); without them it is left out.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
OUT=${OUT:-out}
mkdir -p "$OUT"
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
log() { echo "device_check: $*" | tee -a "$OUT/device_check.log"; }

if ! "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  log "no CUDA device visible to $PY (torch $("$PY" -c 'import torch; print(torch.__version__)' 2>&1))"
  exit 2
fi
"$PY" - <<'PY' | tee -a "$OUT/device_check.log"
import torch
from osp_model.deformable_attention import fused_status
print("device_check:", torch.__version__, torch.cuda.get_device_name(), "| fused on cuda:", fused_status("cuda"))
PY

status=0
log "CUDA tests"
timeout 240 "$PY" -m pytest -q -p no:cacheprovider tests/test_fused_attention_cuda.py 2>&1 | tee "$OUT/cuda_tests.log" | tail -5
[[ ${PIPESTATUS[0]} -eq 0 ]] || status=1

tables=decoder,attention,backbone,backbone_options,fps
if "$PY" -c "import rclpy, mcap, rosbags" 2>/dev/null; then
  tables=$tables,replay
else
  log "no rclpy / bag libraries here: the replay table is left out"
fi
log "osp bench --device cuda --tables $tables"
timeout 300 "$PY" -m osp_ros.cli bench --device cuda --tables "$tables" --out "$OUT/benchmarks_cuda.md" 2>&1 |
  tee "$OUT/bench_cuda.log" | tail -40
[[ ${PIPESTATUS[0]} -eq 0 ]] || status=1
if "$PY" -c "import tensorrt, onnx, onnxruntime" 2>/dev/null; then
  log "TensorRT: export, engines fp32 and fp16, compare with ONNX Runtime"
  "$PY" -m osp_ros.cli export-onnx shipped --out "$OUT/onnx" 2>&1 | tee "$OUT/trt.log" | tail -4
  for prec in fp32 fp16; do
    timeout 600 bash scripts/build_trt_engine.sh "$OUT/onnx" "$prec" >>"$OUT/trt.log" 2>&1 || { status=1; log "engine $prec failed (see trt.log)"; continue; }
    "$PY" -m osp_model.onnx_trt "$OUT/onnx" --precision "$prec" 2>&1 | tee -a "$OUT/device_check.log"
    [[ ${PIPESTATUS[0]} -eq 0 ]] || status=1
  done
else
  log "no tensorrt / onnx / onnxruntime for $PY: TensorRT not checked (pip install tensorrt '.[onnx]')"
fi
log "done, exit $status; tables in $OUT/benchmarks_cuda.md"
exit $status
