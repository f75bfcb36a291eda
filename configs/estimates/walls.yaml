# Mean wall of one job (seconds) per study/stage, per profile and CPU kind: what `asyncwm run`'s
# first ETA uses until the run has timed a stage itself (orchestrator/estimates.py; then the run's
# own means take over, and a later run on the same root uses the root's committed jobs' walls).
# Every number is the `mean` column of `asyncwm status` after a whole run of that profile on
# that kind of 2-core machine with 2 slots; `source` says which run. A kind not listed under a
# profile was never measured with it: the nearest measured kind's numbers are used and the
# progress view says so. CPU kinds (from /proc/cpuinfo's flags):
#   amx          Intel Xeon with AMX-BF16 (and AVX512-BF16)
#   avx512_bf16  AVX512-BF16 without AMX (AMD EPYC)
#   avx512       AVX-512 without bf16 instructions; measured as the Xeon with
#                ONEDNN_MAX_CPU_ISA=AVX512_CORE (a stand-in; a real such Xeon was never run whole,
#                and its training step is about 1.5x slower than the stand-in's)
# Not measured at all: the `paper` profile (no whole run on any kind; benchmarks/device_check.py
# estimates its grid at about 531 h on one 2-core AMX machine), and any kind other than these three.

smoke:
  avx512_bf16:
    source: "asyncwm run --profile smoke --root /tmp/cli-est (624 jobs, 3 m 33 s), code 18d09bd (job code as a425563), 2026-12-25, 2-core AMD EPYC AVX512-BF16 shared with another measurement (load average about 7): pessimistic"
    stages:
      act1/train_policy: 14.2
      act1/collect: 0.7
      act1/train: 0.36
      act1/evaluate: 0.29
      act2/control: 0.63
      act2/reference_control: 1.0
      act3/toy_data: 0.24
      act3/train: 0.41
      act3/probe: 0.25
      finetune/finetune: 0.80
      finetune/evaluate: 0.30
  # amx and avx512: never measured per stage (the whole smoke grid took 1 m 11 s on the Xeon AMX kind,
  # docs/BENCHMARKS.md); the avx512_bf16 numbers stand in

local:
  avx512_bf16:
    source: "whole local run of 531e5ac from a clean clone, 2026-12-25, AMD EPYC AVX512-BF16, nothing else on the cores (run 1 h 33 m 40 s)"
    stages:
      act1/train_policy: 855.6
      act1/collect: 10.3
      act1/train: 26.2
      act1/evaluate: 5.7
      act2/control: 14.1
      act2/reference_control: 6.2
      act3/toy_data: 1.3
      act3/train: 90.4
      act3/probe: 0.9
      finetune/finetune: 22.4
      finetune/evaluate: 4.4
  # amx and avx512: not measured at these budgets (their runs of the earlier, smaller Act 1 are in
  # CHANGELOG.md); the avx512_bf16 numbers stand in, and the progress view says so

paper: {}   # never run whole on any kind (see above)
