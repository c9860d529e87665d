# cleanrl's ppo_procgen, as its defaults set it (vwxyzjn/cleanrl, cleanrl/ppo_procgen.py), for the learning
# check of docs/procgen.md: the feed-forward IMPALA-CNN agent on StarPilot, easy mode, unlimited levels,
# 64 envs x 256 steps, 3 epochs x 8 minibatches of single steps, Adam lr 5e-4 (eps 1e-5, not annealed),
# gamma 0.999, GAE lambda 0.95, clip 0.2 (the value loss too), entropy 0.01, value 0.5, grad norm 0.5, and
# the rewards divided by a running std of the gamma = 0.999 return and clipped to [-10, 10]. The paper's
# LSTM agents in the same setting: model.recurrent=true model.critic=baseline|dynamic.
env:
  game: starpilot
  distribution_mode: easy
  num_levels: 0            # unlimited: every episode a new level, so the test split is not held out
model:
  critic: baseline
  recurrent: false
algo:
  reward_norm_gamma: 0.999 # cleanrl's NormalizeReward(gamma=args.gamma); train-procgen's is 0.99
trainer:
  total_steps: 500000
