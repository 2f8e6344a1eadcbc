#!/usr/bin/env bash
# The GPU measurements still owed, in priority order, each under its own time limit and logged to
# $OUT/log.txt as it goes (a cut call keeps what finished). Every command was run on the CPU at
# small sizes first. Run from the repository root on the device machine:
#   OUT=/some/dir bash benchmarks/gpu_pending.sh
# #19: MJX env steps/s; #15: signature overhead; #17: the one-GPU row of the scaling table;
# #16: the fused rollout kernels against the jnp path, their kernel counts, Kheperax beside us,
# and command buffers.
set -u
OUT=${OUT:?set OUT to the folder for the results}
L=$OUT/log.txt
step() { local t=$1; shift; echo "=== $(date +%T) $*" >> "$L"; timeout "$t" "$@" >> "$L" 2>&1; echo "=== rc $? $(date +%T)" >> "$L"; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/device.txt" 2>&1
step 100 python3 benchmarks/throughput.py --env antmaze,ant,kuka_push --batches 200,4096 --generation-steps 0 --repeats 3 --out "$OUT/throughput_mjx.json"
step 80 python3 benchmarks/signatures.py overhead --batches 200,4096,32768 --repeats 3 --out "$OUT/sig_overhead.json"
step 110 python3 benchmarks/scaling.py --algo ns --budget 100000 --seeds-per-device 15 --compare-vmap --no-scaling --no-progress --out "$OUT/scaling.json"
step 130 python3 benchmarks/kernels.py --envs curling,hardmaze,collectball,billiard --batches 200,32768 --no-sweep --repeats 3 --out "$OUT/kernels.json"
step 30 python3 benchmarks/kernels.py count --batch 200 --out "$OUT/kernel_counts.json"
step 100 python3 benchmarks/peers.py --fused --repeats 3 --out "$OUT/peers.json"
# #16 item 2: the rollout's while loop as a CUDA graph (XLA command buffers with WHILE), against
# the default flags in the same call; last, as the cheapest to lose.
CB="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
step 45 python3 benchmarks/throughput.py --env hardmaze,curling --batches 200 --generation-steps 0 --repeats 3 --out "$OUT/cmdbuf_off.json"
step 45 env XLA_FLAGS="$CB" python3 benchmarks/throughput.py --env hardmaze,curling --batches 200 --generation-steps 0 --repeats 3 --out "$OUT/cmdbuf_on.json"
echo done >> "$L"
