# Dynamic SAVN, the dynamic critic (paper §5, Table 2); shared settings in navigation_savn_base.yaml.
_base_: navigation_savn_base.yaml
model:
  critic: dynamic
