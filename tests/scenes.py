"""Small hand-built scenes shared by the model tests (the generators live in the model)."""

from model.synthetic import crowd, plan_from, walker

__all__ = ["crowd", "plan_from", "walker"]
