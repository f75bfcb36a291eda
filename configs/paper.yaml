# paper: full fidelity (the paper's settings), for a GPU cluster. The one full profile: every other
# profile (local, smoke, or a FILE.yaml of yours) names `base: paper` (or another profile) and the fields it changes.
name: paper
precision: auto        # auto | bf16 | fp32 for world-model training/inference. auto: bf16 where it is faster
                       # (CUDA with native bf16; a CPU with AMX-BF16, or AVX512-BF16 when a measured probe says so), else fp32
device: auto           # auto | cpu | cuda. A task reserving a GPU (num_gpus > 0) needs CUDA and fails with the
                       # reason where it is missing; a task reserving none runs on the CPU. cpu: every task on the CPU
max_jobs: 20000        # a plan with more jobs is refused (raise it for a bigger grid)
seeds: [0, 1, 2]       # training seed = schedule seed of a cell
rungs: [A-ZOH, F-blind, F]
model: {d_model: 128, n_layer: 4, n_head: 4, context: 32}
train: {lr: 3.0e-4, weight_decay: 0.01, grad_clip: 1.0, batch_size: 128, epochs: 15}
eval: {horizon: 50, stride: 10}   # rollout start points every `stride` steps of the test episodes
act1:
  envs: [Ant-v4, HalfCheetah-v4, Walker2d-v4]
  schedules: [periodic, jitter10, jitter50]
  policy: {steps: 300000, checkpoint_every: 25000, eval_every: 25000, eval_episodes: 5, seed: 0}
  collect: {episodes: 400, max_steps: 1000, deterministic: false, seed: 0, terminate_when_unhealthy: true}
  model: {d_model: 128, n_layer: 4, n_head: 4}
  train: {epochs: 15}
  # ours, not the paper's: Act 1's positive control. HalfCheetah collected with its SAC policy, each command
  # reaching the actuators only when obs 8 (root x velocity, slow tier) refreshes under the cell's schedule
  # and held in between; trained and evaluated as any Act 1 cell (world = latched). null: no control
  latched: {env: HalfCheetah-v4, schedules: [jitter50], gate_channel: 8}
act2:                  # closed-loop CEM control on Act 1's policies and checkpoints
  envs: [Ant-v4, HalfCheetah-v4, Walker2d-v4]
  schedules: [periodic, jitter50]
  eval_seeds: {Ant-v4: 6, HalfCheetah-v4: 3, Walker2d-v4: 3}   # evaluation seeds 0..n-1 per env
  reference_seeds: 3     # evaluation seeds of the simulator (reference) planner per env
  episodes: 5            # episodes per evaluation seed
  max_steps: 500
  cem: {candidates: 256, elites: 50, iterations: 5, beta: 0.3}
  horizon: {Ant-v4: 12, HalfCheetah-v4: 25, Walker2d-v4: 12}
  context_mode: sliding  # sliding (exact 32-token window) | growing (KV cache, shorter real context) | recompute
  velocity: mean         # forward velocity from the mean of the before/after velocity readings
  terminate_when_unhealthy: true
finetune:
  schedules: [periodic, jitter50]
  arms: [aligned, teacher_forced]
  epochs: 5
  lr: 1.0e-4
  rollout_batch: 32
  steps_per_epoch: null   # null = one teacher-forced epoch of windows, for both arms
act3:
  worlds: [reveal, causal]
  schedules: [periodic, jitter50]
  toy: {episodes: 2000, steps: 100, m: 2, alpha: 0.9, dt: 0.1}
  probe: {pairs: 8, probe_seed: 12345}
verdicts:              # bounds of the report's verdicts (equivalence: TOST at alpha; see analysis/verdicts.py)
  alpha: 0.05
  act3_bound_frac: 0.10  # Act 3: 10 % of the causal target (true peak separation)
  act1_bound: 0.01       # Act 1 and fine-tuning: +-0.01 slow-tier ZOH skill at k=50
  act2_bound_frac: 0.10  # Act 2: non-superiority / equivalence bound, 10 % of the env's simulator reference return
                         #   (per cell on returns; pooled rows on returns normalised by each env's reference)
  act2_planner_frac: 0.50  # Act 2 instrument check: an env is judged only where the learned planner's return
                           #   (F-blind and F, each schedule) is shown above 50 % of the reference planner's mean
                           #   (one-sided t over evaluation seeds: the CEM searches residuals around SAC, so a point
                           #   share passes even at smoke); a planner not shown to control cannot show ttr's effect
  act3_check_frac: 0.30  # Act 3 sensitivity check (sensor_faithful / causal / periodic): every rung within
                         #   target +-30 % (TOST, two-sided). The paper's F sensor-faithful is ~84 % of its target
                         #   (16 % off): it clears with 14 points of margin; an overshoot past 130 % fails
  finetune_gate_bound: 0.002  # fine-tuning gate (arm - teacher_forced, slow-tier ZOH skill k=50): "equivalent to 0"
                              #   only within +-0.002, half the paper's gate effect (~+0.004), so a gate of the
                              #   paper's size is never called zero; the gate holds on a two-sided "differs from 0"
resources:             # per-task Ray resources; each task sets torch threads to its num_cpus
  # GPU shares: NOT measured yet (no GPU was available when they were set); run
  # `python benchmarks/device_check.py` on the target node and size them from its figures. Reasoning for
  # the starting shares: a paper training (0.8M parameters, batch 128 x 32) or a CEM decision keeps an H100
  # busy for a few percent of each step (kernel-launch bound), so what limits a node is its CPU cores
  # (one per GPU task to launch kernels) and not GPU memory (~1 GB per process). Start at 8 trainings or
  # control jobs per H100 (num_gpus 0.125; 2 cores each = 16 cores per GPU) and run NVIDIA MPS on the node
  # (`nvidia-cuda-mps-control -d`): without it processes sharing a GPU time-slice, with it their kernels
  # overlap. Every GPU task runs in a fresh worker process (its CUDA context ends with it). Probes (about
  # 1 s each) and the CPU-bound stages run on the CPU.
  toy_data: {num_cpus: 1, num_gpus: 0}
  train: {num_cpus: 2, num_gpus: 0.125}
  probe: {num_cpus: 1, num_gpus: 0}
  train_policy: {num_cpus: 1, num_gpus: 0}
  collect: {num_cpus: 1, num_gpus: 0}
  finetune: {num_cpus: 1, num_gpus: 0.125}
  evaluate: {num_cpus: 1, num_gpus: 0.1}
  control: {num_cpus: 1, num_gpus: 0.125}
  reference_control: {num_cpus: 2, num_gpus: 0}
ray: {num_cpus: 0, max_retries: 3}   # num_cpus 0 = all cores of a local cluster; max_retries = system failures
