# smoke: the full crossing with tiny budgets (tests; a few minutes on 2 cores).
name: smoke
precision: fp32
device: cpu
seeds: [0, 1, 2]
rungs: [A-ZOH, F-blind, F]
model: {d_model: 32, n_layer: 1, n_head: 2, context: 32}
train: {lr: 1.0e-3, weight_decay: 0.01, grad_clip: 1.0, batch_size: 32, epochs: 2}
eval: {horizon: 50, stride: 20}   # rollout start points every `stride` steps of the test episodes
act1:
  envs: [Ant-v4, HalfCheetah-v4, Walker2d-v4]
  schedules: [periodic, jitter10, jitter50]
  policy: {steps: 300, checkpoint_every: 150, eval_every: 150, eval_episodes: 1, seed: 0}
  collect: {episodes: 10, max_steps: 120, deterministic: false, seed: 0, terminate_when_unhealthy: false}
  model: {d_model: 32, n_layer: 1, n_head: 2}
  train: {epochs: 1}
act2:
  envs: [Ant-v4, HalfCheetah-v4, Walker2d-v4]
  schedules: [periodic, jitter50]
  eval_seeds: {Ant-v4: 2, HalfCheetah-v4: 1, Walker2d-v4: 1}
  reference_seeds: 1
  episodes: 2
  max_steps: 6
  cem: {candidates: 8, elites: 2, iterations: 1, beta: 0.3}
  horizon: {Ant-v4: 3, HalfCheetah-v4: 3, Walker2d-v4: 3}
  context_mode: sliding
  velocity: mean
  terminate_when_unhealthy: false
finetune:
  schedules: [periodic, jitter50]
  arms: [aligned, teacher_forced]
  epochs: 1
  lr: 1.0e-4
  rollout_batch: 8
  steps_per_epoch: 2
act3:
  worlds: [reveal, causal]
  schedules: [periodic, jitter50]
  toy: {episodes: 40, steps: 100, m: 2, alpha: 0.9, dt: 0.1}
  probe: {pairs: 2, probe_seed: 12345}
resources:
  toy_data: {num_cpus: 1, num_gpus: 0}
  train: {num_cpus: 1, num_gpus: 0}
  probe: {num_cpus: 1, num_gpus: 0}
  train_policy: {num_cpus: 1, num_gpus: 0}
  collect: {num_cpus: 1, num_gpus: 0}
  finetune: {num_cpus: 1, num_gpus: 0}
  evaluate: {num_cpus: 1, num_gpus: 0}
  control: {num_cpus: 1, num_gpus: 0}
  reference_control: {num_cpus: 1, num_gpus: 0}
ray: {num_cpus: 0, max_retries: 3}
