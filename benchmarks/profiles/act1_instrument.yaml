# Act 1's instrument on HalfCheetah alone with its latched control, on data from a 30K-step policy (`local`
# itself now uses 50K steps; override with --set act1.policy.steps=50000 or 100000):
#   asyncwm run --profile benchmarks/profiles/act1_instrument.yaml --study act1 --root R
# then vary the training length with --set act1.train.epochs=45 (and --set 'rungs=[F-blind, F]' for the
# control's delta alone). docs/BENCHMARKS.md ("Act 1's instrument") has what it measured.
base: local
name: act1-instrument
act1:
  envs: [HalfCheetah-v4]
  schedules: [jitter50]
  policy: {steps: 30000, checkpoint_every: 10000, eval_every: 10000, eval_episodes: 2}
  collect: {episodes: 200, max_steps: 400}
  model: {d_model: 128, n_layer: 4, n_head: 4}   # the paper's model
  train: {epochs: 15}
