"""Evaluation: jitted rollouts of any policy (:mod:`.rollout`), policies compared on the same
episodes (:mod:`.compare`), per-metric summaries (:mod:`.summary`) and the simulation throughput
benchmark (:mod:`.bench`)."""

from stigmax.evaluation.compare import evaluate_entries
from stigmax.evaluation.rollout import evaluate, make_evaluate, rollout_states
from stigmax.evaluation.summary import summarize

__all__ = ["evaluate", "evaluate_entries", "make_evaluate", "rollout_states", "summarize"]
