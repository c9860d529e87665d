# A sanity setting for the navigation agents: one room type (kitchen), 2 training scenes, one
# target class (Bowl), and start states at most 3 steps from a view of it. An untrained agent
# succeeds in a few episodes out of a hundred; A3C must learn it (README, Visual navigation).
_base_: navigation_base.yaml
env:
  navigation:
    room_types: [kitchen]
    train_scenes: 2
    val_scenes: 1
    test_scenes: 1
    targets: {kitchen: [Bowl]}
    max_shortest_path: 3
model:
  critic: dynamic
algo:
  num_workers: 4
  num_steps: 10
  lr: 1.0e-3
trainer:
  total_steps: 200000
  checkpoint_every_n_updates: 100
eval:
  every_n_updates: 100
  num_episodes: 100
  num_envs: 10
diagnostics:
  figures_every_n_updates: 100
logger:
  experiment: navigation_small
