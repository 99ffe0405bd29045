"""qdray.memory: the learner's process keeps freed blocks instead of faulting them in again."""

import subprocess
import sys
import textwrap

import pytest

from qdray import loop, memory
from qdray.config import load_config

glibc_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")

# Four 8 MB blocks alive at once, then freed, round after round (the shape of a learner step's
# activations): the page faults of the last rounds, per round.
_ROUNDS = textwrap.dedent(
    """
    import resource, sys
    import numpy as np
    from qdray import memory
    if sys.argv[1] == "keep":
        assert memory.keep_freed_memory()
    def faults():
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    counts = []
    for _ in range(8):
        start = faults()
        blocks = [np.ones(2 << 20, np.float32) for _ in range(4)]
        del blocks
        counts.append(faults() - start)
    print(max(counts[3:]))
    """
)


def _faults_per_round(how: str) -> int:
    out = subprocess.run(
        [sys.executable, "-c", _ROUNDS, how], capture_output=True, text=True, check=True
    )
    return int(out.stdout)


@glibc_only
def test_freed_blocks_are_reused_without_page_faults():
    pages = 4 * 8 * 2**20 // 4096  # what a round touches
    assert _faults_per_round("keep") < pages // 20
    # With glibc's defaults the same rounds fault a quarter of their pages in again (glibc
    # 2.36: the heap is trimmed back after each round): what the setting is for.
    assert _faults_per_round("default") > pages // 8


@glibc_only
def test_keep_freed_memory_says_whether_it_is_in_force_and_can_be_called_again():
    assert memory.keep_freed_memory() is True
    assert memory.keep_freed_memory() is True


def _point_maze(keep: bool):
    return load_config(
        "experiments/point_maze/qd-td3.toml",
        [f"runtime.keep_freed_memory={str(keep).lower()}", "replay.capacity=1000"],
    )


@pytest.mark.parametrize("keep", [True, False])
def test_the_learner_sets_malloc_only_when_the_config_asks(keep, monkeypatch):
    calls = []
    monkeypatch.setattr(loop, "keep_freed_memory", lambda: calls.append(1) or True)
    loop.Learner(_point_maze(keep), loop.RunSeeds(0))
    assert calls == ([1] if keep else [])
