# Shared defaults: the paper's setup (§4.1) with Cobbe et al. 2019's PPO hyper-parameters.
# Per-run files name this one with `_base_: base.yaml` and override a few keys.
seed: 0
env:
  name: procgen
  game: coinrun
  num_levels: 500
  start_level: 0
  distribution_mode: hard
  num_envs: 64
model:
  critic: dynamic
  num_basis: 6
  recurrent: true
  rl2_inputs: true
algo:
  num_steps: 256
  update_epochs: 3
  num_minibatches: 8
  lr: 5.0e-4
  gamma: 0.999
  gae_lambda: 0.95
  clip_coef: 0.2
  ent_coef: 0.01
  vf_coef: 0.5
  max_grad_norm: 0.5
  adam_eps: 1.0e-5
trainer:
  total_steps: 50000000   # per worker, as in the paper (4 workers x 50M)
  precision: 32-true  # auto: bf16-mixed (conv trunk only) where bf16 is native (AMX-BF16: 1.7x faster updates; avx512_bf16;
                      # CUDA), else 32-true; not the default, as bf16's effect on learning is not settled (docs/speed.md)
  channels_last: true
