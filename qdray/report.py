"""What a run's driver reports, whichever family drives it: QD-TD3's (:class:`qdray.loop.QDRL`)
and the ES family's (:class:`qdray.es.algorithms.ESRun`) both hand :class:`IterationReport`s to
their ``on_iteration``, keep the steps at which they first reached the env's score marks under
the same keys (:class:`ScoreMarks`, :func:`score_mark_key`), measure the same ``coverage`` and
end with the same one-line :class:`PartDied` when a Ray part is gone for good.

It sits below both drivers (numpy alone), so that the two are siblings and neither imports the
other; :mod:`qdray.experiment` and :mod:`qdray.cli` read these names from here whichever family
ran.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class IterationReport:
    """What one iteration did, for progress, MLflow and tests."""

    iteration: int
    env_steps: int
    gradient_steps: int
    metrics: dict[str, float] = field(default_factory=dict)
    # The env steps the run's budget counts, where that is not env_steps (an ES run's
    # perturbations' alone, es.budget_count); None: env_steps.
    budget_steps: int | None = None

    @property
    def counted_steps(self) -> int:
        """The env steps the budget counts."""
        return self.env_steps if self.budget_steps is None else self.budget_steps


def score_mark_key(mark: float) -> str:
    """The summary key of the first env step at which the best score reached ``mark``:
    ``steps_to_score_-30`` for -30."""
    return f"steps_to_score_{mark:g}"


def coverage(outcomes: np.ndarray, bounds, bins: int = 10) -> float:
    """Share of the cells of a ``bins × bins`` grid over the outcome space (first two dimensions)
    that hold an outcome."""
    if len(outcomes) == 0:
        return 0.0
    (x0, x1), (y0, y1) = bounds[:2]
    ix = np.clip(((outcomes[:, 0] - x0) / (x1 - x0) * bins).astype(int), 0, bins - 1)
    iy = np.clip(((outcomes[:, 1] - y0) / (y1 - y0) * bins).astype(int), 0, bins - 1)
    return len(np.unique(ix * bins + iy)) / bins**2


class PartDied(RuntimeError):
    """A part of the run died for good (a policy worker past its restarts, the parameter server
    or the archive actor on Ray; an ES worker past its restarts); the message is one line that
    names it."""


class ScoreMarks:
    """The paper's score of a run's episodes and the env steps at which it first reached the
    env's score marks: what QD-TD3's driver (``qdray.loop.QDRL``) and the ES family's
    (``qdray.es.algorithms.ESRun``) share. Needs ``env_info`` and ``score_reached_at``."""

    def scores(self, final_outcomes: np.ndarray) -> np.ndarray | None:
        """The paper's score of each episode: minus the distance from its final outcome to the
        goal (Table 2 reports the population's best). None for an environment without a goal."""
        return self.env_info.scores(final_outcomes)

    def _score_marks(self) -> tuple[float, ...]:
        """The env's score marks, and its score threshold where that is not one of them."""
        marks, threshold = self.env_info.score_marks, self.env_info.score_threshold
        return marks if threshold is None or threshold in marks else (*marks, threshold)

    @property
    def threshold_reached_at(self) -> int | None:
        """The env step at which the best score first reached the env's score threshold (Table
        2's "steps to -10"); None before, and for an env without one."""
        threshold = self.env_info.score_threshold
        return None if threshold is None else self.score_reached_at.get(score_mark_key(threshold))
