# local: the README's main job on 2 CPU cores. Paper model and optimizer; data sized so that the
# Act 3 positive control is detectable (about 570 optimizer steps per training).
base: paper
name: local
device: cpu
precision: auto       # bf16 where this CPU's bf16 matmul beats fp32 (AMX), else fp32 (inherited from paper; stated here)
eval: {stride: 25}    # rollout start points every 25 steps of the test episodes (paper 10)
act1:                 # reduced budgets (stated in the README/report): SAC 10K steps, 150 x 400-step episodes, d_model 64 / 2 layers, 10 epochs
  policy: {steps: 10000, checkpoint_every: 5000, eval_every: 5000, eval_episodes: 2}
  collect: {episodes: 150, max_steps: 400}
  model: {d_model: 64, n_layer: 2, n_head: 4}
  train: {epochs: 10}
act2:                  # reduced (stated in the report): 1 episode of 60 steps, 64 candidates x 3 iterations, horizon 6
  episodes: 1
  max_steps: 60
  cem: {candidates: 64, elites: 12, iterations: 3}
  horizon: {Ant-v4: 6, HalfCheetah-v4: 6, Walker2d-v4: 6}
finetune:              # reduced: 1 epoch of 8 optimizer steps per arm
  arms: [aligned, teacher_forced, aligned_cutoff]   # + the cutoff-rollout arm (paper: off)
  epochs: 1
  rollout_batch: 16
  steps_per_epoch: 8
resources:             # every stage on one core of this machine
  train: {num_cpus: 1, num_gpus: 0}
  probe: {num_cpus: 1, num_gpus: 0}
  finetune: {num_cpus: 1, num_gpus: 0}
  evaluate: {num_cpus: 1, num_gpus: 0}
  control: {num_cpus: 1, num_gpus: 0}
  reference_control: {num_cpus: 1, num_gpus: 0}
