# paper: full fidelity (the paper's settings), for a GPU cluster. The one full profile: every other
# profile (local, smoke, or a FILE.yaml of yours) names `base: paper` (or another profile) and the fields it changes.
name: paper
precision: bf16        # bf16 | fp32 autocast for world-model training/inference (fp32 kept as reference)
device: auto           # auto | cpu | cuda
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
resources:             # per-task Ray resources; each task sets torch threads to its num_cpus
  toy_data: {num_cpus: 1, num_gpus: 0}
  train: {num_cpus: 2, num_gpus: 0.25}
  probe: {num_cpus: 1, num_gpus: 0.1}
  train_policy: {num_cpus: 1, num_gpus: 0}
  collect: {num_cpus: 1, num_gpus: 0}
  finetune: {num_cpus: 1, num_gpus: 0.25}
  evaluate: {num_cpus: 1, num_gpus: 0.1}
  control: {num_cpus: 1, num_gpus: 0.25}
  reference_control: {num_cpus: 2, num_gpus: 0}
ray: {num_cpus: 0, max_retries: 3}   # num_cpus 0 = all cores of a local cluster; max_retries = system failures
