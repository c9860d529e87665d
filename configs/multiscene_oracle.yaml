# Multi-scene benchmark, oracle critic (beyond the paper): V_hat = sum_i alpha*_i mu_i with alpha*
# the one-hot of the scene's true cluster from t = 0 (src/models/critics.py); shared settings in
# multiscene_base.yaml.
_base_: multiscene_base.yaml
model:
  critic: oracle
