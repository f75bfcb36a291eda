# local: the README's main job on 2 CPU cores. Paper model and optimizer; data sized so that the
# Act 3 positive control is detectable (about 570 optimizer steps per training).
base: paper
name: local
device: cpu
precision: auto       # bf16 where this CPU's bf16 matmul beats fp32 (AMX), else fp32 (inherited from paper; stated here)
eval: {stride: 25}    # rollout start points every 25 steps of the test episodes (paper 10)
act1:                 # the paper's world model, optimizer and 15 epochs (inherited); less data and a shorter SAC:
                      # SAC 50K steps (paper 300K), 200 x 400-step episodes (paper 400 x 1000), two schedules
  schedules: [periodic, jitter50]   # the paper's jitter10 dropped (time); the dose-response is then two-point
  policy: {steps: 50000, checkpoint_every: 25000, eval_every: 25000, eval_episodes: 2}
  collect: {episodes: 200, max_steps: 400}
act2:                  # reduced (stated in the report): 1 episode of 60 steps, 64 candidates x 3 iterations, horizon 6
  episodes: 1
  max_steps: 60
  cem: {candidates: 64, elites: 12, iterations: 3}
  horizon: {Ant-v4: 6, HalfCheetah-v4: 6, Walker2d-v4: 6}
finetune:              # reduced: jitter50 only (paper: periodic and jitter50), 1 epoch of 40 optimizer steps per arm
  schedules: [jitter50]
  arms: [aligned, teacher_forced, aligned_cutoff]   # + the cutoff-rollout arm (paper: off)
  epochs: 1
  rollout_batch: 8         # paper 32; the aligned arms cost about 40 s (aligned) and 75 s (aligned_cutoff) at 16
  steps_per_epoch: 40
resources:             # every stage on one core of this machine
  train: {num_cpus: 1, num_gpus: 0}
  probe: {num_cpus: 1, num_gpus: 0}
  finetune: {num_cpus: 1, num_gpus: 0}
  evaluate: {num_cpus: 1, num_gpus: 0}
  control: {num_cpus: 1, num_gpus: 0}
  reference_control: {num_cpus: 1, num_gpus: 0}
