"""The evolution-strategy family of Table 2, on the same environments, record and runtime as
QD-TD3: ES, NS-ES, NSR-ES, NSRA-ES and ME-ES (explore, exploit, explore-exploit).

:mod:`qdray.es.core` is the math, :mod:`qdray.es.evaluate` the workers' episodes,
:mod:`qdray.es.algorithms` the driver, :mod:`qdray.es.distributed` the Ray workers. A run is a
config whose ``qdrl.variant`` is one of :data:`qdray.config.ES_VARIANTS`, run like any other
(``qdray run experiments/point_maze/ns-es.toml``).
"""
