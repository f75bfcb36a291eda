# local: the README's main job on 2 CPU cores. Paper model and optimizer; data sized so that the
# Act 3 positive control is detectable (about 570 optimizer steps per training).
name: local
precision: bf16
device: cpu
seeds: [0, 1, 2]
rungs: [A-ZOH, F-blind, F]
model: {d_model: 128, n_layer: 4, n_head: 4, context: 32}
train: {lr: 3.0e-4, weight_decay: 0.01, grad_clip: 1.0, batch_size: 128, epochs: 15}
eval: {horizon: 50, stride: 25}   # rollout start points every `stride` steps of the test episodes
act1:                 # reduced budgets (stated in the README/report): SAC 10K steps, 150 x 400-step episodes, d_model 64 / 2 layers, 10 epochs
  envs: [Ant-v4, HalfCheetah-v4, Walker2d-v4]
  schedules: [periodic, jitter10, jitter50]
  policy: {steps: 10000, checkpoint_every: 5000, eval_every: 5000, eval_episodes: 2, seed: 0}
  collect: {episodes: 150, max_steps: 400, deterministic: false, seed: 0, terminate_when_unhealthy: true}
  model: {d_model: 64, n_layer: 2, n_head: 4}
  train: {epochs: 10}
act2:                  # reduced (stated in the report): 1 episode of 60 steps, 64 candidates x 3 iterations, horizon 6
  envs: [Ant-v4, HalfCheetah-v4, Walker2d-v4]
  schedules: [periodic, jitter50]
  eval_seeds: {Ant-v4: 6, HalfCheetah-v4: 3, Walker2d-v4: 3}
  reference_seeds: 3
  episodes: 1
  max_steps: 60
  cem: {candidates: 64, elites: 12, iterations: 3, beta: 0.3}
  horizon: {Ant-v4: 6, HalfCheetah-v4: 6, Walker2d-v4: 6}
  context_mode: sliding
  velocity: mean
  terminate_when_unhealthy: true
finetune:              # reduced: 1 epoch of 8 optimizer steps per arm
  schedules: [periodic, jitter50]
  arms: [aligned, teacher_forced]
  epochs: 1
  lr: 1.0e-4
  rollout_batch: 16
  steps_per_epoch: 8
act3:
  worlds: [reveal, causal]
  schedules: [periodic, jitter50]
  toy: {episodes: 2000, steps: 100, m: 2, alpha: 0.9, dt: 0.1}
  probe: {pairs: 8, probe_seed: 12345}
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
