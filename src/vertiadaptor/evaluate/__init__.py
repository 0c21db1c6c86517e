"""Evaluation on held-out worlds (DESIGN.md section 1: splits by world)."""

from .accuracy import evaluate_run

__all__ = ["evaluate_run"]
