# smoke: the full crossing with tiny budgets (tests; a few minutes on 2 cores).
base: paper
name: smoke
precision: fp32
device: cpu
model: {d_model: 32, n_layer: 1, n_head: 2}
train: {lr: 1.0e-3, batch_size: 32, epochs: 2}
eval: {stride: 20}
act1:
  policy: {steps: 300, checkpoint_every: 150, eval_every: 150, eval_episodes: 1}
  collect: {episodes: 10, max_steps: 120, terminate_when_unhealthy: false}
  model: {d_model: 32, n_layer: 1, n_head: 2}
  train: {epochs: 1}
act2:
  eval_seeds: {Ant-v4: 2, HalfCheetah-v4: 1, Walker2d-v4: 1}
  reference_seeds: 1
  episodes: 2
  max_steps: 6
  cem: {candidates: 8, elites: 2, iterations: 1}
  horizon: {Ant-v4: 3, HalfCheetah-v4: 3, Walker2d-v4: 3}
  terminate_when_unhealthy: false
finetune:
  arms: [aligned, teacher_forced, aligned_cutoff]   # + the cutoff-rollout arm (paper: off)
  epochs: 1
  rollout_batch: 8
  steps_per_epoch: 2
act3:
  toy: {episodes: 40}
  probe: {pairs: 2}
resources:
  train: {num_cpus: 1, num_gpus: 0}
  probe: {num_cpus: 1, num_gpus: 0}
  finetune: {num_cpus: 1, num_gpus: 0}
  evaluate: {num_cpus: 1, num_gpus: 0}
  control: {num_cpus: 1, num_gpus: 0}
  reference_control: {num_cpus: 1, num_gpus: 0}
