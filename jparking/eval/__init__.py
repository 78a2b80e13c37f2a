"""Closed- and open-loop evaluation: metrics, planners, episodes, reports (docs/metrics.md).

`from jparking.eval import run_evaluation` imports the episode machinery on first use only, so
`jparking.eval.metrics` stays a light import for training-time validation.
"""

__all__ = ["run_evaluation"]


def __getattr__(name):
    if name == "run_evaluation":
        from jparking.eval.evaluate import run_evaluation
        return run_evaluation
    raise AttributeError(f"module 'jparking.eval' has no attribute {name!r}")
