# Visual navigation trained by A2C, the synchronous form of A3C (src/algos/a2c.py): the 12 workers
# are one env batch stepped in lockstep, one Adam step per 12 x 50 env steps (dynamic critic).
_base_: navigation_base.yaml
algo:
  name: a2c
  adam_eps_placement: after_correction  # A2C steps torch's Adam (SAVN's eps placement is its shared Adam's)
