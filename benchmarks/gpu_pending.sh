#!/usr/bin/env bash
# The GPU measurements still owed, each under its own time limit and logged to $OUT/log.txt as
# it goes. Every command was run on the CPU at small sizes first. Run from the repository root on
# the device machine (each part fits one 600 s call):
#   OUT=/some/dir bash benchmarks/gpu_pending.sh [1|2|p]
# The results are written to $RESULTS (default /tmp/gpu_results) and packed into $OUT/results.tar
# after every step (atomically), so a cut call keeps what finished and the device tool's limit on
# the number of files that come back never drops one.
# Part 1. #15: signature overhead; #17: the one-GPU row of the scaling table; #16: the fused
# rollout kernels against the jnp path; #19: MJX env steps/s; #16: kernel counts, Kheperax beside
# us, and command buffers.
# Part 2. #19: the ant maze at 32,768 and at 15 seeds x 200 under vmap; #16: whole runs with the
# fused kernels (on by default on a GPU): an NS generation and NS 500k on HardMaze, SERENE 500k at E = 1,
# STAX on Curling for as long as it lasts.
# Part f (#30 items 1-2, first): the fused kernels by default on jax 0.11 -- each kernel's
# lowering, speed and distribution check, then NS and SERENE on HardMaze and Kheperax beside us.
# Part thesis (#31: the chapters at the thesis's scale): `gpu_pending.sh thesis CHAPTER [CELLS]`
# runs `qdjax experiment thesis:CHAPTER --only CELLS` at full scale (15-20 seeds, the thesis's
# budgets) into $RESULTS/CHAPTER with --resume, and packs what a report needs (no checkpoints, the
# first seed's archive only: a full-scale checkpoint is 0.8-1.1 GB, past what a call brings back).
# So each call must finish the cells it names: one cell per call. Measured on an H100 (2026-12-22):
# ns__collectball at 5 seeds x 100k took 112 s, ns_multi__collectball did not finish in 420 s.
#   for c in serene__hardmaze ns__hardmaze ...; do gpu_pending.sh thesis serene $c; done
# Part p: what resolves the most issues per device second, for a session with little device time
# left: #15's and #17's rows, then all of #19's, then #16's kernels.
set -u
OUT=${OUT:?set OUT to the folder for the results}
R=${RESULTS:-/tmp/gpu_results}
PART=${1:-1}
case "$PART" in 1|2|p|f|thesis) ;; *) echo "gpu_pending.sh: part '$PART' is none of 1, 2, p, f, thesis" >&2; exit 2 ;; esac
L=$OUT/log.txt
mkdir -p "$R"
pack() { tar -cf "$OUT/.results.tar" -C "$R" . && mv "$OUT/.results.tar" "$OUT/results.tar"; }
step() {
  local t=$1; shift
  echo "=== $(date +%T) $*" >> "$L"; timeout "$t" "$@" >> "$L" 2>&1; echo "=== rc $? $(date +%T)" >> "$L"
  pack
}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$R/device.txt" 2>&1
sig() { step 80 python3 benchmarks/signatures.py overhead --batches 200,4096,32768 --repeats 3 --out "$R/sig_overhead.json"; }
scaling() { step 110 python3 benchmarks/scaling.py --algo ns --budget 100000 --seeds-per-device 15 --compare-vmap --no-scaling --no-progress --out "$R/scaling.json"; }
kernels() { step 130 python3 benchmarks/kernels.py --envs curling,hardmaze,collectball,billiard --batches 200,32768 --no-sweep --repeats 3 --out "$R/kernels.json"; }
mjx() { step 100 python3 benchmarks/throughput.py --env antmaze,ant,kuka_push --batches 200,4096 --generation-steps 0 --repeats 3 --out "$R/throughput_mjx.json"; }
antmaze_large() {
  step 120 python3 benchmarks/throughput.py --env antmaze --batches 200 --seeds 15 --generation-steps 0 --repeats 3 --out "$R/antmaze_seeds.json"
  step 120 python3 benchmarks/throughput.py --env antmaze --batches 32768 --generation-steps 0 --repeats 2 --out "$R/antmaze_32768.json"
}
case "$PART" in
  thesis)
    CH=${2:?gpu_pending.sh thesis CHAPTER [CELLS]}; CELLS=${3:-*}
    step 560 python3 -m qdjax.cli experiment "thesis:$CH" --out "$R/$CH" --only "$CELLS" --resume --no-progress \
      --checkpoint-every 60
    tar -czf "$OUT/.$CH.tgz" -C "$R" --exclude=checkpoint.npz --exclude='archive_seed[1-9]*.npz' "$CH" \
      && mv "$OUT/.$CH.tgz" "$OUT/$CH.tgz"
    ;;
  2)
    antmaze_large
    step 90 python3 benchmarks/throughput.py --env hardmaze --batches "" --generation-steps 10 --full-run 500000 --full-run-algos ns --out "$R/fused_ns.json"
    step 100 python3 benchmarks/throughput.py --env hardmaze --batches "" --generation-steps 0 --full-run 500000 --full-run-algos serene --out "$R/fused_serene.json"
    # its compile alone took 90 s on an H200 (README): a time limit of 120 s leaves steps to time
    step 170 python3 benchmarks/stax_run.py --work /tmp/stax_work --time-limit 120 --out "$R/fused_stax_curling.json"
    ;;
  f)
    step 240 python3 benchmarks/kernels.py --envs hardmaze,collectball,billiard,curling --batches 200,32768 --no-sweep --repeats 3 --out "$R/kernels.json"
    step 110 python3 benchmarks/throughput.py --env hardmaze --batches "" --generation-steps 10 --full-run 500000 --full-run-algos ns --out "$R/fused_ns.json"
    step 90 python3 benchmarks/peers.py --fused --batches 200,32768 --repeats 3 --out "$R/peers.json"
    step 100 python3 benchmarks/throughput.py --env hardmaze --batches "" --generation-steps 0 --full-run 500000 --full-run-algos serene --out "$R/fused_serene.json"
    ;;
  p)
    sig; scaling; mjx; antmaze_large; kernels
    ;;
  1)
    sig; scaling; kernels; mjx
    step 30 python3 benchmarks/kernels.py count --batch 200 --out "$R/kernel_counts.json"
    step 100 python3 benchmarks/peers.py --fused --repeats 3 --out "$R/peers.json"
    # #16 item 2: the rollout's while loop as a CUDA graph (XLA command buffers with WHILE), against
    # the default flags in the same call; last, as the cheapest to lose.
    CB="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
    step 45 python3 benchmarks/throughput.py --env hardmaze,curling --batches 200 --generation-steps 0 --repeats 3 --out "$R/cmdbuf_off.json"
    step 45 env XLA_FLAGS="$CB" python3 benchmarks/throughput.py --env hardmaze,curling --batches 200 --generation-steps 0 --repeats 3 --out "$R/cmdbuf_on.json"
    ;;
esac
echo done >> "$L"
