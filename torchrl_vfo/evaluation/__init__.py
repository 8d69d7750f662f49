"""Evaluation: rollouts, return statistics and figures."""
from torchrl_vfo.data.evaluate import evaluate_policy
from torchrl_vfo.data.rollout import summarize_returns
from torchrl_vfo.evaluation.plots import (
    plot_benchmark,
    plot_benchmark_curves,
    plot_learning_curve,
    plot_return_distributions,
    plot_runs,
)

__all__ = ["evaluate_policy", "plot_benchmark", "plot_benchmark_curves", "plot_learning_curve", "plot_return_distributions", "plot_runs",
           "summarize_returns"]
