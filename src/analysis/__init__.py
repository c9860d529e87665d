"""The analysis library the tools' command lines call: Gaussian mixtures and their information
criteria (mixtures.py), the true-value estimators' building blocks (true_value_methods.py)."""
