"""Evaluation shared by every algorithm, and plots."""
from quadtorch.evaluation.evaluate import EvalResult, Evaluator

__all__ = ["EvalResult", "Evaluator"]
