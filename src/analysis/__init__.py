"""The analysis library the tools' command lines call: loading runs from MLflow (runs.py), Gaussian
mixtures and their information criteria (mixtures.py), the true-value estimators' building blocks
(true_value_methods.py), writing figures and tables (outputs.py), Table 1 and 2 (paper_tables.py),
the regime map (regime.py) and its mechanism check (mechanism.py)."""
