# Visual navigation (paper §5) with SAVN's non-adaptive A3C setup (Wortsman et al. 2019): 12
# asynchronous Hogwild workers (src/algos/a3c.py). Shared by navigation_{a3c,dynamic_a3c,control_a3c}.yaml;
# navigation_a2c.yaml is the synchronous form (src/algos/a2c.py).
# Scenes: env.navigation.data_dir (synthetic ones are generated there on first use; real THOR
# dumps: docs/navigation.md).
env:
  name: navigation
  game: navigation          # the task's name in MLflow tags and run names
  num_envs: 12              # = algo.num_workers (one env per A3C worker; A2C's env batch)
model:
  critic: dynamic
  num_basis: 6
  hidden_size: 512          # SAVN's LSTM cell
  dropout: 0.25             # SAVN's --dropout_rate, after both 1x1 convs (off at evaluation)
  rl2_inputs: false         # SAVN feeds the previous action distribution instead (src/models/nav_agent.py)
algo:
  name: a3c
  num_workers: 12           # the paper's 12 A3C workers, one process each
  worker_threads: 1         # torch threads per worker
  num_steps: 50             # SAVN's rollout length per worker (or to the episode's end)
  update_epochs: 1          # (PPO only) one gradient step per rollout
  num_minibatches: 1
  lr: 1.0e-4
  adam_eps: 1.0e-3          # SAVN's SharedAdam
  amsgrad: true
  adam_eps_placement: before_correction  # eps on sqrt(v) before the bias correction, as SAVN's SharedAdam
  gamma: 0.99
  gae_lambda: 1.0           # SAVN's tau
  ent_coef: 0.01            # SAVN's beta
  vf_coef: 0.5
  max_grad_norm: 100.0
  norm_adv: false           # A3C uses raw advantages and rewards
  norm_reward: false
  clip_vloss: false         # (PPO only)
trainer:
  total_steps: 6000000      # all workers together; SAVN trains 5M episodes (~10^8 steps) on real THOR
  precision: 32-true        # NavigationAgent computes in fp32 whatever this says (its forward disables autocast)
  channels_last: false
  checkpoint_every_n_updates: 500   # an update = 12 x 50 env steps reported by the workers
eval:
  every_n_updates: 500      # every 300k env steps, and at the end
  num_episodes: 200         # periodic: the first 200 of each split's fixed list (50 per room type); the
                            # final evaluation plays the whole lists (eval.final_num_episodes 0: SAVN's 250 per room type)
  num_envs: 20
  max_steps: 1000           # (fixed lists are always played to their end: each episode is capped)
diagnostics:
  kl_envs: 12
  figures_every_n_updates: 500
  true_values: false        # Monte Carlo true values: possible (the envs clone), but costly
logger:
  experiment: navigation
