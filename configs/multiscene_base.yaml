# The multi-scene benchmark with known scene-specific values (src/envs/multiscene.py, issue 4).
# Shared by multiscene_{baseline,dynamic,control}.yaml; sized so one run takes about a minute on
# 2 CPU cores (tools/multiscene_table.py trains 3 variants x 5 seeds in under 20 minutes).
env:
  name: multiscene
  game: multiscene
  num_envs: 32
  multiscene:
    num_scenes: 64
    test_num_scenes: 256
    num_clusters: 3
    horizon: 16
    obs_noise: 0.1
    cluster_gap: 0.1
    cluster_std: 0.015
    goal_reward: 0.5
model:
  num_basis: 3
  channels: [8, 16, 16]
  hidden_size: 64
algo:
  num_steps: 32            # two 16-step episodes per env and rollout
  num_minibatches: 4
  update_epochs: 3
  lr: 1.0e-3
  gamma: 0.95              # short horizon: sum_t gamma^t over 16 steps is 11.1
  # Raw rewards, so that V_hat is in the units of the Monte Carlo true values (variance/*);
  # and no value clipping, whose 0.2 step is small next to raw values of a few units.
  norm_reward: false
  clip_vloss: false
trainer:
  total_steps: 40960      # 40 updates of 32 envs x 32 steps
  precision: 32-true
  channels_last: true
  checkpoint_every_n_updates: 1000
  progress_bar: false
  torch_threads: 1
eval:
  every_n_updates: 20
  num_episodes: 64
  num_envs: 32
  max_steps: 1000
diagnostics:
  figures_every_n_updates: 0
  true_values: true
  true_values_every_n_updates: 5
  true_values_states: 64         # per measurement, every 5 updates
  true_values_final_states: 256  # at the last update, for the table
  true_values_rollouts: 8
logger:
  experiment: multiscene
