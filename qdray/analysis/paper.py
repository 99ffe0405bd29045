"""The paper's published numbers (Cideron et al. 2020, Tables 1 and 2) and its names of the
variants: the one place in qdray where they are written."""

from __future__ import annotations

import math

#: The paper's name of each variant.
LABELS = {
    "qd-td3": "QD-TD3",
    "d-td3-pareto": "D-TD3 + PARETO",
    "d-td3": "D-TD3",
    "q-td3-pareto": "Q-TD3 + PARETO",
    "q-td3": "Q-TD3",
}

#: The paper's Table 1: (optimises quality, optimises diversity, Pareto selection, episode return
#: mean, std). The text version of the paper lost Q-TD3's first tick; Q-TD3 is the quality-only
#: agent ("training the 4 actors to maximize quality only").
PAPER_TABLE1 = {
    "qd-td3": (True, True, True, -29.0, 1.0),
    "d-td3-pareto": (False, True, True, -35.0, 3.0),
    "d-td3": (False, True, False, -111.0, 59.0),
    "q-td3-pareto": (True, False, True, -128.0, 0.0),
    "q-td3": (True, False, False, -128.0, 0.0),
}

#: The paper's Table 2: (name, variant or None, final perf. mean, std, sampled steps, steps to
#: -10, ratio to QD-TD3); ``inf`` where the paper writes ∞. The evolutionary rows are the ME-ES
#: paper's results, as the QD-RL paper quotes them; every row had 5 seeds.
PAPER_TABLE2 = (
    ("QD-TD3", "qd-td3", -10.0, 10.1, 6e8, 5e8, 1.0),
    ("NS-ES", None, -9.0, 5.6, 1e10, 8e9, 16.0),
    ("NSR-ES", None, -27.0, 0.0, 1e10, math.inf, math.inf),
    ("NSRA-ES", None, -10.0, 11.0, 1e10, 8e9, 16.0),
    ("ME-ES-EXPLORE-EXPLOIT", None, -10.0, 6.0, 1e10, 9e9, 18.0),
    ("ME-ES-EXPLORE", None, -11.7, 6.9, 1e10, 9e9, 18.0),
    ("ME-ES-EXPLOIT", None, -25.8, 0.0, 1e10, math.inf, math.inf),
    ("Q-TD3", "q-td3", -26.0, 2.0, 3e8, math.inf, math.inf),
)
PAPER_SEEDS = 5
