"""The rollout: the recurrent runner, the rollout DataModule and its storage, and evaluation."""
