"""The analysis library the tools' command lines call: loading runs from MLflow (runs.py), Gaussian
mixtures and their information criteria (mixtures.py), the true-value estimators' building blocks
(true_value_methods.py)."""
