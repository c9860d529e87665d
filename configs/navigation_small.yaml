# A sanity setting for the navigation agents: one room type (kitchen), 2 training scenes, one
# target class (Bowl), and start states at most 3 steps from a view of it (not SAVN's: its starts
# are any state at horizon 0). An untrained agent succeeds in a few episodes out of a hundred;
# A3C must learn it (docs/navigation.md).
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
  update_steps: 2000        # log, measure the diagnostics and pause the workers every 2000 env steps
trainer:
  total_steps: 100000
  checkpoint_every_n_updates: 10
eval:
  every_n_updates: 10
  num_episodes: 100         # periodic: the first 100 of each split's fixed list
  num_envs: 10
diagnostics:
  figures_every_n_updates: 10
logger:
  experiment: navigation_small
