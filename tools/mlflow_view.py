"""Write the headline runs view into MLflow experiments and print the URL that opens it.

    python -m tools.mlflow_view [--experiment NAME ...] [--tracking-uri URI] [--host http://127.0.0.1:5000]

The view (src/runtime/mlflow_view.py): the tags variant, algo and seed and the final evaluation's
train and test numbers as columns, the runs grouped by variant. Training runs write it into their
experiment already; this tool writes it into experiments made before that, or into all of a store's
(without --experiment). Then `mlflow ui --backend-store-uri URI` and open the printed URL.
Exit 0; 2 on a missing experiment or store.
"""
from __future__ import annotations

import sys

from src.cli import ArgumentParser
from src.errors import ConfigError
from src.runtime.mlflow_view import view_url, write_headline_view
from src.runtime.quiet import quiet_third_party
from src.runtime.tracking import check_tracking_uri, store_exists, tracking_uri
from tools.cli import one_line_errors


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.mlflow_view", description=__doc__.split("\n")[0])
    p.add_argument("--experiment", action="append", default=None, help="experiment name; repeatable (default: all)")
    p.add_argument("--tracking-uri", default=None, help="MLflow store (default: $MLFLOW_TRACKING_URI or "
                                                        "sqlite:///mlruns/mlflow.db)")
    p.add_argument("--host", default="http://127.0.0.1:5000", help="where `mlflow ui` serves the store")
    return p.parse_args(argv)


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    import mlflow  # lazy: ~3 s, after the arguments are checked

    quiet_third_party()
    uri = args.tracking_uri or tracking_uri()
    if not store_exists(uri):
        raise ConfigError(f"no MLflow store at {uri} (--tracking-uri names another)")
    check_tracking_uri(uri)
    client = mlflow.MlflowClient(uri)
    if args.experiment:
        exps = []
        for name in args.experiment:
            exp = client.get_experiment_by_name(name)
            if exp is None:
                raise ConfigError(f"--experiment {name}: no such experiment in {uri}")
            exps.append(exp)
    else:
        exps = [e for e in client.search_experiments() if e.name != "Default"]
    print(f".venv/bin/mlflow ui --backend-store-uri {uri}")
    for exp in exps:
        runs = client.search_runs([exp.experiment_id], max_results=1)
        family = runs[0].data.tags.get("env_family", "other") if runs else "other"
        write_headline_view(client, exp.experiment_id, family)
        print(f"{exp.name}: {view_url(exp.experiment_id, host=args.host)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
