# Multi-scene benchmark, oracle critic after the cue (beyond the paper): alpha* uniform until the
# step that first shows the cue, then the one-hot of the scene's true cluster: what the agent could
# know (src/models/critics.py); shared settings in multiscene_base.yaml.
_base_: multiscene_base.yaml
model:
  critic: oracle_after_cue
