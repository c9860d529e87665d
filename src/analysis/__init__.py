"""The analysis library the tools' command lines call (each tool keeps its parsing, sweep
definition, MLflow run and writing): loading runs from MLflow (runs.py), Gaussian mixtures and their
information criteria (mixtures.py), writing figures and tables (outputs.py), Table 1 and 2
(paper_tables.py), seed-aware comparisons (comparison.py), the multi-scene table (multiscene.py),
variance saturation (saturation.py), the GMM/AIC choice of N_b (value_clusters.py), the true-value
estimators (true_value_methods.py) and their matrix (true_value_matrix.py), the regime map
(regime.py) and its mechanism check (mechanism.py)."""
