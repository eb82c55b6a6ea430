#!/usr/bin/env bash
# TensorRT engines of an `osp export-onnx` directory: backbone and decoder, fp32 or fp16, with
# optimisation profiles for 1..6 cameras and 1..MAX_POINTS points (the node's chunk size).
#
#   bash scripts/build_trt_engine.sh EXPORT_DIR [fp32|fp16] [MAX_POINTS]
#
# Writes EXPORT_DIR/backbone.<precision>.engine and decoder.<precision>.engine. Uses trtexec
# when it is on PATH, else polygraphy (pip install polygraphy tensorrt). Needs an NVIDIA GPU:
# an engine is built for the GPU it is built on.
# NOT RUN YET: no GPU was lent while this was written (issue 27); scripts/device_check.sh runs it.
set -euo pipefail
DIR=${1:?usage: build_trt_engine.sh EXPORT_DIR [fp32|fp16] [MAX_POINTS]}
PREC=${2:-fp32}
MAXP=${3:-16384}
PY=${PYTHON:-python3}
[[ $PREC == fp32 || $PREC == fp16 ]] || { echo "precision must be fp32 or fp16, got $PREC" >&2; exit 2; }
[[ -f $DIR/osp_onnx.json ]] || { echo "$DIR: no osp_onnx.json (run osp export-onnx first)" >&2; exit 2; }

# min / opt / max shapes of every input from the sidecar: N cameras 1 / 6 / 6, P points 1 / MAXP / MAXP.
shapes() {  # $1 = backbone|decoder, $2 = min|opt|max, $3 = trtexec|polygraphy
  "$PY" - "$DIR/osp_onnx.json" "$1" "$2" "$3" "$MAXP" <<'PY'
import json, sys
side, part, which, tool, maxp = json.load(open(sys.argv[1])), sys.argv[2], sys.argv[3], sys.argv[4], int(sys.argv[5])
ncam = len(side["cameras"])
sub = {"N": {"min": 1, "opt": ncam, "max": ncam}[which], "P": {"min": 1, "opt": maxp, "max": maxp}[which]}
dims = [(i["name"], [sub.get(d, d) for d in i["shape"]]) for i in side[part]["inputs"]]
if tool == "trtexec":
    print(",".join(f"{n}:{'x'.join(map(str, s))}" for n, s in dims))
else:
    print(" ".join(f"{n}:[{','.join(map(str, s))}]" for n, s in dims))
PY
}

for part in backbone decoder; do
  onnx=$DIR/$part.onnx
  engine=$DIR/$part.$PREC.engine
  echo "build_trt_engine: $onnx -> $engine ($PREC)"
  if command -v trtexec >/dev/null; then
    flags=()
    [[ $PREC == fp16 ]] && flags+=(--fp16)
    trtexec --onnx="$onnx" --saveEngine="$engine" "${flags[@]}" \
      --minShapes="$(shapes $part min trtexec)" --optShapes="$(shapes $part opt trtexec)" \
      --maxShapes="$(shapes $part max trtexec)" --memPoolSize=workspace:4096M
  else
    flags=()
    [[ $PREC == fp16 ]] && flags+=(--fp16)
    # shellcheck disable=SC2046  # one word per input shape
    "$PY" -m polygraphy convert "$onnx" -o "$engine" "${flags[@]}" \
      --trt-min-shapes $(shapes $part min polygraphy) --trt-opt-shapes $(shapes $part opt polygraphy) \
      --trt-max-shapes $(shapes $part max polygraphy)
  fi
done
