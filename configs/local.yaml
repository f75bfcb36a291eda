# local: the README's main job on 2 CPU cores. Paper model and optimizer; data sized so that the
# Act 3 positive control is detectable (about 570 optimizer steps per training).
name: local
precision: bf16
device: cpu
seeds: [0, 1, 2]
rungs: [A-ZOH, F-blind, F]
model: {d_model: 128, n_layer: 4, n_head: 4, context: 32}
train: {lr: 3.0e-4, weight_decay: 0.01, grad_clip: 1.0, batch_size: 128, epochs: 15}
eval: {horizon: 50, stride: 10}
act3:
  worlds: [reveal, causal]
  schedules: [periodic, jitter50]
  toy: {episodes: 2000, steps: 100, m: 2, alpha: 0.9, dt: 0.1}
  probe: {pairs: 8, probe_seed: 12345}
resources:
  toy_data: {num_cpus: 1, num_gpus: 0}
  train: {num_cpus: 1, num_gpus: 0}
  probe: {num_cpus: 1, num_gpus: 0}
ray: {num_cpus: 0, max_retries: 3}
