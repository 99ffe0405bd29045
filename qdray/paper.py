"""The paper's published numbers (Cideron et al. 2020, Tables 1 and 2) and its names of the
variants: the one place in qdray where they are written. The analysis compares runs with them,
and the budget projection of ``qdray bench iteration`` takes Table 2's sampled steps. The
variants' ids are :mod:`qdray.config`'s; Table 2's threshold of -10 is the ANT-MAZE entry of the
environment registry, which reports when a run crosses it."""

from __future__ import annotations

import math

from qdray.config import (
    D_TD3,
    D_TD3_PARETO,
    ES,
    ME_ES_EXPLOIT,
    ME_ES_EXPLORE,
    ME_ES_EXPLORE_EXPLOIT,
    NS_ES,
    NSR_ES,
    NSRA_ES,
    Q_TD3,
    Q_TD3_PARETO,
    QD_TD3,
)

#: The paper's name of each variant.
LABELS = {
    QD_TD3: "QD-TD3",
    D_TD3_PARETO: "D-TD3 + PARETO",
    D_TD3: "D-TD3",
    Q_TD3_PARETO: "Q-TD3 + PARETO",
    Q_TD3: "Q-TD3",
    # Table 2's evolutionary rows (and plain ES, which the table does not have).
    ES: "ES",
    NS_ES: "NS-ES",
    NSR_ES: "NSR-ES",
    NSRA_ES: "NSRA-ES",
    ME_ES_EXPLORE_EXPLOIT: "ME-ES-EXPLORE-EXPLOIT",
    ME_ES_EXPLORE: "ME-ES-EXPLORE",
    ME_ES_EXPLOIT: "ME-ES-EXPLOIT",
}

#: The paper's Table 1: (optimises quality, optimises diversity, Pareto selection, episode return
#: mean, std). The text version of the paper lost Q-TD3's first tick; Q-TD3 is the quality-only
#: agent ("training the 4 actors to maximize quality only").
PAPER_TABLE1 = {
    QD_TD3: (True, True, True, -29.0, 1.0),
    D_TD3_PARETO: (False, True, True, -35.0, 3.0),
    D_TD3: (False, True, False, -111.0, 59.0),
    Q_TD3_PARETO: (True, False, True, -128.0, 0.0),
    Q_TD3: (True, False, False, -128.0, 0.0),
}

#: The paper's Table 2: (name, variant or None, final perf. mean, std, sampled steps, steps to
#: -10, ratio to QD-TD3); ``inf`` where the paper writes ∞. The evolutionary rows are the ME-ES
#: paper's results, as the QD-RL paper quotes them; every row had 5 seeds.
PAPER_TABLE2 = (
    (LABELS[QD_TD3], QD_TD3, -10.0, 10.1, 6e8, 5e8, 1.0),
    (LABELS[NS_ES], NS_ES, -9.0, 5.6, 1e10, 8e9, 16.0),
    (LABELS[NSR_ES], NSR_ES, -27.0, 0.0, 1e10, math.inf, math.inf),
    (LABELS[NSRA_ES], NSRA_ES, -10.0, 11.0, 1e10, 8e9, 16.0),
    (LABELS[ME_ES_EXPLORE_EXPLOIT], ME_ES_EXPLORE_EXPLOIT, -10.0, 6.0, 1e10, 9e9, 18.0),
    (LABELS[ME_ES_EXPLORE], ME_ES_EXPLORE, -11.7, 6.9, 1e10, 9e9, 18.0),
    (LABELS[ME_ES_EXPLOIT], ME_ES_EXPLOIT, -25.8, 0.0, 1e10, math.inf, math.inf),
    (LABELS[Q_TD3], Q_TD3, -26.0, 2.0, 3e8, math.inf, math.inf),
)
PAPER_SEEDS = 5
