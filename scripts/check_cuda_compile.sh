#!/usr/bin/env bash
# Compile-only check of the CUDA ops (csrc/cuda/) against a CUDA build of torch, with no GPU.
#
#   bash scripts/check_cuda_compile.sh            # exit 0: compiles (or SKIP), 1: compile error
#
# * csrc/cuda/*.cu (raw CUDA, no torch headers) -> nvcc -c for every arch in
#   TORCH_CUDA_ARCH_LIST (default "8.0;9.0": A100, H100/H200);
# * csrc/cuda/ops_cuda.cpp (the torch glue) -> c++ -c against the CUDA torch's headers;
# * every lgu::cuda launcher the glue calls must be defined by the kernels (nm), so a
#   signature drift between launch.h users fails here, not at import on a GPU box.
#
# The CUDA torch lives in its own venv (${LGU_RECON_CUDA_VENV:-~/.cache/lgu_recon/cuda-venv}),
# created on first use with `pip install torch==<LGU_RECON_CUDA_TORCH:-2.14.1>` (about 5.5 GB,
# about 70 s from the local wheel store) and reused afterwards.  Where nvcc or that torch is
# not available the check prints SKIP and exits 0 (LGU_RECON_CUDA_CHECK_STRICT=1: exit 1).
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
export CUDA_HOME="${CUDA_HOME:-/usr/local/cuda}"
ARCHS="${TORCH_CUDA_ARCH_LIST:-8.0;9.0}"
VENV="${LGU_RECON_CUDA_VENV:-$HOME/.cache/lgu_recon/cuda-venv}"
TORCH_VERSION="${LGU_RECON_CUDA_TORCH:-2.14.1}"
OUT="${LGU_RECON_CUDA_CHECK_OUT:-$(mktemp -d)}"
T0=$(date +%s)

skip() {
  echo "check_cuda_compile: SKIP: $*"
  if [ "${LGU_RECON_CUDA_CHECK_STRICT:-0}" = "1" ]; then exit 1; fi
  exit 0
}

NVCC="$CUDA_HOME/bin/nvcc"
[ -x "$NVCC" ] || skip "no nvcc at $NVCC (set CUDA_HOME)"
CXX="${CXX:-c++}"
command -v "$CXX" >/dev/null || skip "no C++ compiler ($CXX)"

# -- the CUDA torch, in its own venv --------------------------------------------------------
VPY="$VENV/bin/python"
have_cuda_torch() {
  [ -x "$VPY" ] && "$VPY" -c "import torch, sys; sys.exit(0 if torch.version.cuda else 1)" \
    >/dev/null 2>&1
}
if ! have_cuda_torch; then
  echo "check_cuda_compile: installing torch==$TORCH_VERSION (CUDA build) into $VENV ..."
  mkdir -p "$(dirname "$VENV")"
  python3 -m venv "$VENV" || skip "cannot create the venv $VENV"
  if ! "$VENV/bin/pip" install -q "torch==$TORCH_VERSION" >"$OUT/pip.log" 2>&1; then
    tail -3 "$OUT/pip.log" || true
    skip "torch==$TORCH_VERSION is not installable here (log: $OUT/pip.log)"
  fi
  have_cuda_torch || skip "torch==$TORCH_VERSION installed but has no CUDA"
fi
T1=$(date +%s)

read -r -a INFO < <(CUDA_HOME="$CUDA_HOME" "$VPY" - 2>/dev/null <<'EOF'
import os, sysconfig, torch
from torch.utils import cpp_extension as c
site = os.path.dirname(os.path.dirname(torch.__file__))
print(int(torch._C._GLIBCXX_USE_CXX11_ABI), torch.__version__, sysconfig.get_paths()["include"],
      os.path.join(site, "nvidia", "cu13", "include"), *c.include_paths("cuda"))
EOF
)
[ "${#INFO[@]}" -ge 5 ] || skip "cannot read the include paths of the CUDA torch in $VENV"
ABI="${INFO[0]}"
echo "check_cuda_compile: torch ${INFO[1]}, nvcc $("$NVCC" --version | sed -n 's/.*release \([0-9.]*\).*/\1/p'), archs $ARCHS"
INCLUDES=(-I"$ROOT/csrc/include" -I"$ROOT/csrc/cuda" -I"${INFO[2]}" -I"${INFO[3]}" -I"$CUDA_HOME/include")
for p in "${INFO[@]:4}"; do INCLUDES+=(-I"$p"); done

GENCODE=()
IFS=';' read -r -a ARCH_ARRAY <<<"${ARCHS// /;}"
for a in "${ARCH_ARRAY[@]}"; do
  [ -n "$a" ] || continue
  n="${a//./}"
  n="${n%+PTX}"
  GENCODE+=(-gencode "arch=compute_$n,code=sm_$n")
done

status=0
# -- kernels: raw CUDA ----------------------------------------------------------------------
for cu in "$ROOT"/csrc/cuda/*.cu; do
  obj="$OUT/$(basename "$cu" .cu).cu.o"
  t=$(date +%s)
  if "$NVCC" -c -std=c++17 -O3 -Xcompiler -fPIC "${GENCODE[@]}" -I"$ROOT/csrc/include" \
      -Werror all-warnings "$cu" -o "$obj" >"$obj.log" 2>&1; then
    echo "check_cuda_compile: ok   $(realpath --relative-to="$ROOT" "$cu") ($(( $(date +%s) - t )) s)"
  else
    echo "check_cuda_compile: FAIL $(realpath --relative-to="$ROOT" "$cu"):"
    grep -m 20 -E "error|warning" "$obj.log" || head -30 "$obj.log"
    status=1
  fi
done

# -- glue: torch C++ against the CUDA torch headers -----------------------------------------
for cpp in "$ROOT"/csrc/cuda/*.cpp; do
  obj="$OUT/$(basename "$cpp" .cpp).o"
  t=$(date +%s)
  # torch >= 2.14 headers need C++20
  if "$CXX" -c -std=c++20 -O0 -fPIC -Wall -Werror=return-type \
      -D_GLIBCXX_USE_CXX11_ABI="$ABI" -DTORCH_API_INCLUDE_EXTENSION_H \
      -DTORCH_EXTENSION_NAME=lgu_recon_cuda_check "${INCLUDES[@]}" "$cpp" -o "$obj" >"$obj.log" 2>&1; then
    echo "check_cuda_compile: ok   $(realpath --relative-to="$ROOT" "$cpp") ($(( $(date +%s) - t )) s)"
  else
    echo "check_cuda_compile: FAIL $(realpath --relative-to="$ROOT" "$cpp"):"
    grep -m 20 -E "error" "$obj.log" || head -30 "$obj.log"
    status=1
  fi
done

# -- every launcher the glue calls is defined by the kernels --------------------------------
if [ "$status" = 0 ]; then
  need=$(nm -C --undefined-only "$OUT"/*.o 2>/dev/null | grep -o 'lgu::cuda::[^ ].*' | sort -u || true)
  have=$(nm -C --defined-only "$OUT"/*.cu.o 2>/dev/null | grep -o 'lgu::cuda::[^ ].*' | sort -u || true)
  missing=$(comm -23 <(echo "$need") <(echo "$have") | sed '/^$/d' || true)
  if [ -n "$missing" ]; then
    echo "check_cuda_compile: FAIL launchers called but not defined by the kernels:"
    echo "$missing"
    status=1
  else
    echo "check_cuda_compile: ok   $(echo "$need" | sed '/^$/d' | wc -l) launchers resolved"
  fi
fi

T2=$(date +%s)
echo "check_cuda_compile: $([ "$status" = 0 ] && echo PASSED || echo FAILED) (torch venv $(( T1 - T0 )) s, compile $(( T2 - T1 )) s)"
exit "$status"
