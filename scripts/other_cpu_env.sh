#!/usr/bin/env bash
# Prints `VAR=value` words that make this machine compute like a CPU of the other family, for
# the portability pass of .ci/run: numpy's OpenBLAS kernel of the other family (Intel Xeon
# machines take the AMD EPYC one, Haswell; AMD machines the Intel one, SkylakeX, where
# AVX-512 exists), torch's AVX2 kernels instead of AVX-512 (ATen and MKL), and one torch
# thread, so that reductions split and round as they would elsewhere.
set -euo pipefail
if grep -q AuthenticAMD /proc/cpuinfo 2>/dev/null && grep -qw avx512f /proc/cpuinfo; then
  blas=SkylakeX
else
  blas=Haswell
fi
echo "OPENBLAS_CORETYPE=$blas ATEN_CPU_CAPABILITY=avx2 MKL_ENABLE_INSTRUCTIONS=AVX2 OMP_NUM_THREADS=1"
