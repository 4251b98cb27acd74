#!/usr/bin/env bash
# scripts/gpu-check.sh [run]: the GPU checks and figures on a machine with an NVIDIA GPU. It probes
# the machine (nvidia-smi, onnxruntime-gpu's library, the CUDA libraries it links), runs the
# provider checks (tests/gpu.rs) against the real binary, and tools/gpu_check.py measures the
# figures and writes the report, $OUT/gpu-check.txt. `stage`, `receive`, `prune-fatbin LIB SM` and
# `report OUT` are tools/gpu_check.py's: they carry onnxruntime-gpu and the binaries to a GPU
# machine without the package index (docs/execution-providers.md#the-gpu-check).
#
# Exit status: 0 all passed; 1 a check or a figure failed (the report says which; the rest ran);
# 2 an unknown mode; 3 no usable NVIDIA GPU (nvidia-smi missing or failing); 4 no onnxruntime-gpu,
# or a CUDA library it links is missing (the last line says what to install); 5 no binaries,
# staged parts missing, or no model.
#
# onnxruntime-gpu: ORT_GPU_LIB, else the staged parts, else GPU_VENV (target/gpu-venv), which
# INSTALL=1 makes: python3 -m venv GPU_VENV && GPU_VENV/bin/pip install "onnxruntime-gpu[cuda,cudnn]"
# The binaries: the staged ones, else cargo's (then `cargo test --test gpu -- --ignored` checks).
# Settings: ORT_GPU_PYTHONPATH, NVIDIA_SMI, SERVER_BIN, BENCH_BIN, CPU_ORT_LIB, MODEL (auto:
# bench-models/vit-b32, made when missing), TENSORRT (auto|1|0), TRT_LIB_DIR, COSINE_MIN (0.999),
# STRICT (0; 1: a skip fails), BENCH (1; 0: checks only), THREADS (2), WINDOW_S (4), ROUNDS (2),
# BUDGET_S (420), OUT (runs/gpu-check), PYTHON (python3), EXPORTER (dynamo, then legacy).
set -euo pipefail
REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$REPO"
ORT_VERSION=${ORT_VERSION:-$(sed -n 's/^ORT_VERSION ?= //p' Makefile)}
PYTHON=${PYTHON:-python3} OUT=${OUT:-runs/gpu-check} GPU_VENV=${GPU_VENV:-target/gpu-venv}
SMI=${NVIDIA_SMI:-nvidia-smi} TOOL=("$PYTHON" "$REPO/tools/gpu_check.py")
export UNPACKED=${UNPACKED:-$REPO/target/gpu-unpacked}
INSTALL_HINT="pip install \"onnxruntime-gpu[cuda,cudnn]==$ORT_VERSION\""

stop() { # CODE WHY: the reason is the last line, on stderr and in the report
    printf '# reward-server GPU check\n\nSTOPPED (exit %s): %s\n' "$1" "$2" >"$OUT/gpu-check.txt"
    printf 'gpu-check: %s\n' "$2" >&2
    exit "$1"
}

case ${1:-run} in
run) ;;
stage | receive | prune-fatbin | report) exec "${TOOL[@]}" "$@" ;;
-h | --help | help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//' && exit 0 ;;
*) echo "gpu-check: unknown mode $1: run, stage, receive, prune-fatbin, report or help" >&2 && exit 2 ;;
esac
mkdir -p "$OUT" && OUT=$(cd "$OUT" && pwd) && UNPACKED=$(realpath -m "$UNPACKED")
rm -f "$OUT"/{gpu-check.txt,nvidia-smi.txt,tests.txt,checks.jsonl,figures.json,log.txt}

# 1. The GPU and its driver.
command -v "$SMI" >/dev/null || stop 3 "no NVIDIA GPU here: $SMI not found (this runs on a machine with an NVIDIA GPU and its driver)"
"$SMI" >"$OUT/nvidia-smi.txt" 2>&1 || stop 3 "no usable NVIDIA GPU: $SMI failed: $(grep -v '^\s*$' "$OUT/nvidia-smi.txt" | tail -n 1)"
GPU=$("$SMI" --query-gpu=name,compute_cap,driver_version,memory.total --format=csv,noheader | sed -n 1p)
SM=$(cut -d, -f2 <<<"$GPU" | tr -d ' .')
echo "gpu-check: GPU $GPU" >&2

# 2. onnxruntime-gpu's library, its providers and the CUDA libraries they link.
"${TOOL[@]}" unpack || stop 5 "the staged parts are incomplete (above): carry the missing ones with receive"
if [[ ${INSTALL:-0} == 1 && ! -x $GPU_VENV/bin/python ]]; then
    { "$PYTHON" -m venv "$GPU_VENV" && "$GPU_VENV/bin/pip" install --quiet "onnxruntime-gpu[cuda,cudnn]==$ORT_VERSION"; } >&2 ||
        stop 4 "pip could not install onnxruntime-gpu==$ORT_VERSION into $GPU_VENV: is the package index reachable?"
fi
# A directory names the library in it; else the staged one, the virtualenv's, Python's own.
if [[ -d ${ORT_GPU_LIB:-} ]]; then ORT_GPU_LIB=$ORT_GPU_LIB/libonnxruntime.so.$ORT_VERSION; fi
python_site=$("$PYTHON" -c 'import onnxruntime, os; print(os.path.dirname(os.path.dirname(onnxruntime.__file__)))' 2>/dev/null || true)
for site in "$UNPACKED/site" "$GPU_VENV"/lib/python3*/site-packages "$python_site"; do
    lib=$site/onnxruntime/capi/libonnxruntime.so.$ORT_VERSION
    if [[ -z ${ORT_GPU_LIB:-} && -f $lib && -f ${lib%/*}/libonnxruntime_providers_cuda.so ]]; then ORT_GPU_LIB=$lib; fi
done
[[ -n ${ORT_GPU_LIB:-} ]] || stop 4 "no onnxruntime-gpu library: INSTALL=1 $0 installs it into $GPU_VENV ($INSTALL_HINT); or set ORT_GPU_LIB to its libonnxruntime.so.$ORT_VERSION; without the package index, stage it (scripts/gpu-check.sh stage)"
[[ -f $ORT_GPU_LIB ]] || stop 4 "ORT_GPU_LIB=$ORT_GPU_LIB is not a file"
ORT_GPU_LIB=$(realpath "$ORT_GPU_LIB")
CAPI=$(dirname "$ORT_GPU_LIB")
for p in shared cuda; do
    [[ -f $CAPI/libonnxruntime_providers_$p.so ]] || stop 4 "no libonnxruntime_providers_$p.so beside $ORT_GPU_LIB: not onnxruntime-gpu's library ($INSTALL_HINT)"
done
if [[ -f $UNPACKED/PRUNED_SM && $CAPI == "$UNPACKED"/* && $(<"$UNPACKED/PRUNED_SM") != "$SM" ]]; then
    stop 4 "the staged CUDA provider keeps only sm_$(<"$UNPACKED/PRUNED_SM") kernels; this GPU is sm_$SM: stage again without PRUNE_SM"
fi
SITE=${ORT_GPU_PYTHONPATH:-}
if [[ -z $SITE && $CAPI == */onnxruntime/capi ]]; then SITE=${CAPI%/onnxruntime/capi}; fi
dirs=$("${TOOL[@]}" cuda-lib-dirs "$SITE")
for d in /usr/local/nvidia/lib64 /usr/local/cuda/lib64 /usr/local/cuda/targets/x86_64-linux/lib "${TRT_LIB_DIR:-}"; do
    if [[ -n $d && -d $d ]]; then dirs=${dirs:+$dirs:}$d; fi
done
export LD_LIBRARY_PATH=$dirs${LD_LIBRARY_PATH:+${dirs:+:}$LD_LIBRARY_PATH}
links=$(ldd "$CAPI/libonnxruntime_providers_cuda.so" 2>&1) || stop 4 "ldd cannot read $CAPI/libonnxruntime_providers_cuda.so: $links"
missing=$(awk '/not found/ {print $1}' <<<"$links" | sort -u | xargs)
[[ -z $missing ]] || stop 4 "the CUDA provider cannot load: $missing not found (LD_LIBRARY_PATH=$LD_LIBRARY_PATH): $INSTALL_HINT installs them, or add their folder to LD_LIBRARY_PATH"
cudnn=$(ldconfig -p 2>/dev/null | awk '/libcudnn\.so\.9/ {print $NF; exit}' || true)
IFS=: read -ra libdirs <<<"$LD_LIBRARY_PATH"
for f in "${libdirs[@]/%//libcudnn.so.9}"; do if [[ -e $f ]]; then cudnn=$f; fi; done
[[ -n $cudnn ]] || stop 4 "no libcudnn.so.9 (cuDNN 9 for CUDA 13): $INSTALL_HINT, or the nvidia-cudnn-cu13 wheel"
echo "gpu-check: onnxruntime-gpu $ORT_GPU_LIB; its CUDA provider's libraries load; cuDNN $cudnn" >&2

# 3. The binaries (the staged ones, else cargo's) and the model.
if [[ -x $UNPACKED/bin/gpu-tests ]]; then
    bins=$UNPACKED/bin checks=("$UNPACKED/bin/gpu-tests")
elif command -v cargo >/dev/null; then
    cargo build --release -p reward-server --bin reward-server --bin reward-bench >>"$OUT/log.txt" 2>&1 ||
        stop 5 "cargo build --release failed (log.txt)"
    bins=$REPO/target/release checks=(cargo test --release --test gpu --)
else
    stop 5 "no binaries: install Rust (cargo), or stage them from a machine that has it (scripts/gpu-check.sh stage)"
fi
SERVER_BIN=${SERVER_BIN:-$bins/reward-server} BENCH_BIN=${BENCH_BIN:-$bins/reward-bench}
[[ -x $SERVER_BIN && -x $BENCH_BIN ]] || stop 5 "no $SERVER_BIN or $BENCH_BIN"
grep -q -- --trt-engine-cache <<<"$("$SERVER_BIN" --help)" || stop 5 "$SERVER_BIN predates --device: build or stage it again"
MODEL=${MODEL:-auto} note=""
if [[ $MODEL == auto ]]; then
    MODEL=bench-models/vit-b32
    if [[ ! -f $MODEL/onnx/vision_model.onnx ]] && ! timeout 900 "${TOOL[@]}" make-model "$MODEL" >>"$OUT/log.txt" 2>&1; then
        note="bench-models/vit-b32 could not be made (log.txt): models/snake-clip instead, whose figures do not compare with the README's"
        [[ ${STRICT:-0} != 1 ]] || stop 5 "$note (STRICT=1)"
        MODEL=models/snake-clip
    fi
fi
[[ -f $MODEL/onnx/vision_model.onnx ]] || stop 5 "MODEL=$MODEL has no onnx/vision_model.onnx"

# 4. The provider checks (tests/gpu.rs), then the figures and the report (tools/gpu_check.py).
echo "gpu-check: the provider checks: ${checks[*]} --ignored (tests.txt) ..." >&2
tests_rc=0
REWARD_TEST_GPU_LIB=$ORT_GPU_LIB REWARD_TEST_GPU_MODEL=$MODEL REWARD_TEST_SERVER_BIN=$SERVER_BIN \
    REWARD_TEST_GPU_RECORD=$OUT/checks.jsonl REWARD_TEST_CPU_LIB=${CPU_ORT_LIB:-} \
    REWARD_TEST_TENSORRT=${TENSORRT:-auto} REWARD_TEST_GPU_COSINE_MIN=${COSINE_MIN:-0.999} \
    REWARD_TEST_GPU_STRICT=${STRICT:-0} REWARD_TEST_GPU_THREADS=${THREADS:-2} \
    timeout 1800 "${checks[@]}" --ignored --test-threads 1 >"$OUT/tests.txt" 2>&1 || tests_rc=$?
exec "${TOOL[@]}" figures --out "$OUT" --tests-rc "$tests_rc" --server "$SERVER_BIN" --bench "$BENCH_BIN" \
    --lib "$ORT_GPU_LIB" --model "$MODEL" --site "$SITE" --gpu "$GPU" --model-note "$note" --elapsed "$SECONDS"
