"""The optimiser benchmark runs every optimiser on both shapes, and its optimisers are the ones
it names (the times themselves are not asserted)."""

import numpy as np
import torch

from qdray import td3
from qdray.bench.learner import OPTIMISERS, SHAPES, _learner_with, bench_optimiser


def test_bench_optimiser_reports_every_optimiser_for_both_shapes():
    result = bench_optimiser(rounds=1, calls={"point_maze": 2, "ant_maze": 1})
    assert set(result) == set(SHAPES)
    for row in result.values():
        assert set(row) == set(OPTIMISERS)
        assert row["adam_fused"]["ratio_to_qdray"] == 1.0


def test_each_benchmarked_learner_steps_with_its_own_optimiser():
    shape = SHAPES["point_maze"]
    settings = {}
    for name, make in OPTIMISERS.items():
        learner, batch = _learner_with(shape, make)
        optimisers = [v for v in vars(learner).values() if isinstance(v, torch.optim.Optimizer)]
        assert len(optimisers) == 2, "the critics' and the actors' optimisers"
        settings[name] = {(o.defaults["fused"], o.defaults["foreach"]) for o in optimisers}
        learner.update(*batch)
        assert np.isfinite(learner.actor_params()).all()
    assert settings == {
        "adam_fused": {(True, None)},
        "adam_foreach": {(None, True)},
        "adam_for_loop": {(None, False)},
    }
    assert td3._adam not in OPTIMISERS.values()  # the learner's own is put back
