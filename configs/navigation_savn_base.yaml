# SAVN (Wortsman et al. 2019), the self-adaptive navigation agent of the paper's Table 2: A3C's
# 12 Hogwild workers (navigation_base.yaml) plus inner steps on a learned interaction loss during
# every episode, at train and at test time, and a meta-update through them (src/algos/savn.py).
# Shared by navigation_{savn,dynamic_savn,control_savn}.yaml.
_base_: navigation_base.yaml
algo:
  name: savn
  num_steps: 30             # a rollout is one whole training episode (env.navigation.train_max_steps)
  savn:
    adapt_every: 6          # SAVN's main.py: args.num_steps = 6 for its SAVN model
    gradient_limit: 4       # SAVN's --gradient_limit
    inner_lr: 1.0e-4        # SAVN's --inner_lr
  update_steps: 600         # log, measure the diagnostics and pause the workers every 600 env steps (as A3C's 12 x 50)
  max_grad_norm: .inf       # SAVN's savn_train.py does not clip its meta-gradient (A3C's 100 stays in navigation_base.yaml)
logger:
  experiment: navigation
