"""Evaluation on unseen worlds (docs/design.md section 6b): the protocol, the metrics, results.json."""

from .protocol import EvalProtocol, EvalWorld, load_eval_worlds
from .config import EvaluateConfig
from .results import evaluate_runs

__all__ = ["EvalProtocol", "EvalWorld", "load_eval_worlds", "EvaluateConfig", "evaluate_runs"]
