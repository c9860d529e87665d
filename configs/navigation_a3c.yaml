# Visual navigation, baseline critic (paper §5, Table 2); shared settings in navigation_base.yaml.
_base_: navigation_base.yaml
model:
  critic: baseline
